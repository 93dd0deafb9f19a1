//! AdamW with parameter groups (own learning rate and weight decay each) and a serialisable
//! state, so that a resumed run continues exactly; and the cosine schedule with linear warm-up.
use std::collections::HashMap;

use candle_core::{backprop::GradStore, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

/// Hyper-parameters of one parameter group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupConfig {
    pub lr: f64,
    pub weight_decay: f64,
}

/// A named group of variables.
pub struct ParamGroup {
    pub name: String,
    pub config: GroupConfig,
    pub vars: Vec<(String, Var)>,
}

/// AdamW (decoupled weight decay). Weight decay applies to matrices (rank ≥ 2) only.
pub struct AdamW {
    pub groups: Vec<ParamGroup>,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: usize,
    m: HashMap<String, Tensor>,
    v: HashMap<String, Tensor>,
}

impl AdamW {
    pub fn new(groups: Vec<ParamGroup>, beta1: f64, beta2: f64) -> Self {
        Self {
            groups,
            beta1,
            beta2,
            eps: 1e-8,
            step: 0,
            m: HashMap::new(),
            v: HashMap::new(),
        }
    }

    /// One update; `lr_scale` multiplies every group's learning rate (the schedule).
    pub fn step(&mut self, grads: &GradStore, lr_scale: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(t);
        let c2 = 1.0 - b2.powi(t);
        for g in &self.groups {
            let lr = g.config.lr * lr_scale;
            for (name, var) in &g.vars {
                let Some(grad) = grads.get(var.as_tensor()) else {
                    continue;
                };
                let m = match self.m.get(name) {
                    Some(m) => ((m * b1)? + (grad * (1.0 - b1))?)?,
                    None => (grad * (1.0 - b1))?,
                };
                let v = match self.v.get(name) {
                    Some(v) => ((v * b2)? + (grad.sqr()? * (1.0 - b2))?)?,
                    None => (grad.sqr()? * (1.0 - b2))?,
                };
                let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + self.eps)?)?;
                let theta = var.as_tensor();
                let mut next = (theta - (update * lr)?)?;
                if var.rank() >= 2 && g.config.weight_decay > 0.0 {
                    next = (next - (theta * (lr * g.config.weight_decay))?)?;
                }
                var.set(&next.detach())?;
                self.m.insert(name.clone(), m.detach());
                self.v.insert(name.clone(), v.detach());
            }
        }
        Ok(())
    }

    /// Moments by name (`m.NAME`, `v.NAME`), for checkpoints.
    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (k, t) in &self.m {
            out.insert(format!("m.{k}"), t.clone());
        }
        for (k, t) in &self.v {
            out.insert(format!("v.{k}"), t.clone());
        }
        out
    }

    /// Restores moments saved by `state` and the step count.
    pub fn load_state(&mut self, state: HashMap<String, Tensor>, step: usize) {
        self.m.clear();
        self.v.clear();
        for (k, t) in state {
            if let Some(name) = k.strip_prefix("m.") {
                self.m.insert(name.to_string(), t);
            } else if let Some(name) = k.strip_prefix("v.") {
                self.v.insert(name.to_string(), t);
            }
        }
        self.step = step;
    }
}

/// Learning-rate multiplier at `step` of `total`: linear warm-up over `warmup` steps, then
/// cosine decay to `min_ratio`.
pub fn cosine_with_warmup(step: usize, warmup: usize, total: usize, min_ratio: f64) -> f64 {
    if warmup > 0 && step < warmup {
        return (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1);
    let p = ((step - warmup.min(step)) as f64 / span as f64).min(1.0);
    min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn schedule_shape() {
        assert!((cosine_with_warmup(0, 10, 100, 0.0) - 0.1).abs() < 1e-12);
        assert!((cosine_with_warmup(9, 10, 100, 0.0) - 1.0).abs() < 1e-12);
        assert!((cosine_with_warmup(10, 10, 100, 0.0) - 1.0).abs() < 1e-12);
        assert!((cosine_with_warmup(55, 10, 100, 0.0) - 0.5).abs() < 1e-9);
        assert!(cosine_with_warmup(100, 10, 100, 0.1) - 0.1 < 1e-12);
    }

    #[test]
    fn adamw_minimises_a_quadratic_and_resumes_exactly() {
        let make = || {
            let w = Var::from_tensor(&Tensor::new(&[[3.0f32, -2.0]], &Device::Cpu).expect("t"))
                .expect("var");
            let opt = AdamW::new(
                vec![ParamGroup {
                    name: "w".into(),
                    config: GroupConfig {
                        lr: 0.1,
                        weight_decay: 0.0,
                    },
                    vars: vec![("w".into(), w.clone())],
                }],
                0.9,
                0.999,
            );
            (w, opt)
        };
        let loss = |w: &Var| w.as_tensor().sqr().and_then(|s| s.sum_all());
        let (w, mut opt) = make();
        for _ in 0..5 {
            let g = loss(&w).and_then(|l| l.backward()).expect("grad");
            opt.step(&g, 1.0).expect("step");
        }
        // Save, continue 5 steps; restore into a fresh optimiser, continue 5: identical.
        let saved_w = w.as_tensor().copy().expect("copy");
        let saved_state = opt.state();
        for _ in 0..5 {
            let g = loss(&w).and_then(|l| l.backward()).expect("grad");
            opt.step(&g, 1.0).expect("step");
        }
        let a: Vec<f32> = w
            .as_tensor()
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("a");
        let (w2, mut opt2) = make();
        w2.set(&saved_w).expect("set");
        opt2.load_state(saved_state, 5);
        for _ in 0..5 {
            let g = loss(&w2).and_then(|l| l.backward()).expect("grad");
            opt2.step(&g, 1.0).expect("step");
        }
        let b: Vec<f32> = w2
            .as_tensor()
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("b");
        assert_eq!(a, b);
        assert!(a.iter().all(|x| x.abs() < 2.5), "moved towards 0: {a:?}");
    }
}
