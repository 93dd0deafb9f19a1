//! AdamW with parameter groups (own learning rate and weight decay each) and a serialisable
//! state, so that a resumed run continues exactly; and the cosine schedule with linear warm-up.
use std::collections::HashMap;

use candle_core::{backprop::GradStore, Device, Result, Shape, Storage, Tensor, Var};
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
    /// Each parameter's moments, by name, updated in place.
    moments: HashMap<String, Moments>,
}

/// A parameter's first and second moments.
struct Moments {
    m: Vec<f32>,
    v: Vec<f32>,
    shape: Shape,
}

impl AdamW {
    pub fn new(groups: Vec<ParamGroup>, beta1: f64, beta2: f64) -> Self {
        Self {
            groups,
            beta1,
            beta2,
            eps: 1e-8,
            step: 0,
            moments: HashMap::new(),
        }
    }

    /// One update; `lr_scale` multiplies every group's learning rate (the schedule).
    ///
    /// One pass over each parameter's elements (moments, bias correction, update, decay) in
    /// place of the dozen whole-tensor operations of its formula, each of which allocated a
    /// tensor the size of the parameter (the 8x6 model's video projection is 20M values). The
    /// arithmetic is the formula's, operation for operation in f32 (the f64 constants rounded
    /// as candle rounds them), so the result is bit for bit the same
    /// (`fused_step_equals_the_formula_bit_for_bit`).
    pub fn step(&mut self, grads: &GradStore, lr_scale: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(t);
        let c2 = 1.0 - b2.powi(t);
        for g in &self.groups {
            let lr = g.config.lr * lr_scale;
            let k = Constants {
                b1: b1 as f32,
                one_minus_b1: (1.0 - b1) as f32,
                b2: b2 as f32,
                one_minus_b2: (1.0 - b2) as f32,
                inv_c1: (1.0 / c1) as f32,
                inv_c2: (1.0 / c2) as f32,
                eps: self.eps as f32,
                lr: lr as f32,
                decay: None,
            };
            for (name, var) in &g.vars {
                let Some(grad) = grads.get(var.as_tensor()) else {
                    continue;
                };
                // Decay on matrices only.
                let decays = var.rank() >= 2 && g.config.weight_decay > 0.0;
                let k = Constants {
                    decay: decays.then_some((lr * g.config.weight_decay) as f32),
                    ..k
                };
                let theta = var.as_tensor();
                let shape = theta.shape().clone();
                let len = shape.elem_count();
                // Zero moments give the formula's first step to the bit: 0 · β + g(1 − β) is
                // g(1 − β), whose `+ 0` already made any −0 a +0.
                let moments = self.moments.entry(name.clone()).or_insert_with(|| Moments {
                    m: vec![0.0; len],
                    v: vec![0.0; len],
                    shape: shape.clone(),
                });
                if moments.shape != shape || grad.elem_count() != len {
                    return Err(candle_core::Error::Msg(format!(
                        "AdamW: {name}: parameter {:?}, gradient {:?}, moments {:?}",
                        shape.dims(),
                        grad.dims(),
                        moments.shape.dims()
                    )));
                }
                let mut next = vec![0.0f32; len];
                with_values(theta, |theta| {
                    with_values(grad, |grad| {
                        adamw_update(theta, &mut next, &mut moments.m, &mut moments.v, grad, &k)
                    })
                })??;
                var.set(&Tensor::from_vec(next, shape, theta.device())?)?;
            }
        }
        Ok(())
    }

    /// Moments by name (`m.NAME`, `v.NAME`), for checkpoints.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        let dev = Device::Cpu;
        for (k, mo) in &self.moments {
            out.insert(
                format!("m.{k}"),
                Tensor::from_slice(&mo.m, mo.shape.clone(), &dev)?,
            );
            out.insert(
                format!("v.{k}"),
                Tensor::from_slice(&mo.v, mo.shape.clone(), &dev)?,
            );
        }
        Ok(out)
    }

    /// Restores moments saved by `state` and the step count.
    pub fn load_state(&mut self, state: HashMap<String, Tensor>, step: usize) -> Result<()> {
        self.moments.clear();
        for (k, t) in &state {
            let Some(name) = k.strip_prefix("m.") else {
                continue;
            };
            let v = state.get(&format!("v.{name}")).ok_or_else(|| {
                candle_core::Error::Msg(format!("optimizer state: `m.{name}` without `v.{name}`"))
            })?;
            if v.shape() != t.shape() {
                return Err(candle_core::Error::Msg(format!(
                    "optimizer state: `m.{name}` {:?} and `v.{name}` {:?} differ",
                    t.dims(),
                    v.dims()
                )));
            }
            self.moments.insert(
                name.to_string(),
                Moments {
                    m: t.flatten_all()?.to_vec1()?,
                    v: v.flatten_all()?.to_vec1()?,
                    shape: t.shape().clone(),
                },
            );
        }
        self.step = step;
        Ok(())
    }
}

/// The f32 constants of one parameter's update, rounded from f64 as candle's scalar operations
/// round them (`T::from_f64`).
#[derive(Clone, Copy)]
struct Constants {
    b1: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    inv_c1: f32,
    inv_c2: f32,
    eps: f32,
    lr: f32,
    /// lr × weight decay, for the parameters that decay.
    decay: Option<f32>,
}

/// `f` of a tensor's f32 values in order: the storage itself where the tensor is a contiguous
/// CPU tensor (gradients and parameters are), else a copy.
fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (Storage::Cpu(cpu), Some((start, end))) = (&*storage, layout.contiguous_offsets()) {
            return Ok(f(&cpu.as_slice::<f32>()?[start..end]));
        }
    }
    Ok(f(&t.flatten_all()?.to_vec1::<f32>()?))
}

/// AdamW on one parameter's values (all of one length, checked by the caller), in chunks on
/// rayon's threads. Each element's arithmetic is the whole-tensor formula's (`x * a + b` for
/// candle's scalar operations, whose `+ 0` turns −0 into +0 as it does there), so the chunking
/// cannot change a bit.
fn adamw_update(
    theta: &[f32],
    out: &mut [f32],
    m: &mut [f32],
    v: &mut [f32],
    g: &[f32],
    k: &Constants,
) {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 16;
    out.par_chunks_mut(CHUNK)
        .zip(theta.par_chunks(CHUNK))
        .zip(m.par_chunks_mut(CHUNK))
        .zip(v.par_chunks_mut(CHUNK))
        .zip(g.par_chunks(CHUNK))
        .for_each(|((((out, theta), m), v), g)| {
            for i in 0..out.len() {
                let gi = g[i];
                let gm = gi * k.one_minus_b1 + 0.0;
                let gv = (gi * gi) * k.one_minus_b2 + 0.0;
                let mi = (m[i] * k.b1 + 0.0) + gm;
                let vi = (v[i] * k.b2 + 0.0) + gv;
                let update = (mi * k.inv_c1 + 0.0) / ((vi * k.inv_c2 + 0.0).sqrt() * 1.0 + k.eps);
                let old = theta[i];
                let mut next = old - (update * k.lr + 0.0);
                if let Some(d) = k.decay {
                    next -= old * d + 0.0;
                }
                out[i] = next;
                m[i] = mi;
                v[i] = vi;
            }
        });
}

/// AdamW on one variable as whole-tensor candle operations: the formula [`AdamW::step`] computes
/// in one pass, kept as its reference (the bit-for-bit test, `benches/adamw.rs`).
#[derive(Default)]
pub struct ReferenceAdamW {
    pub step: usize,
    pub m: Option<Tensor>,
    pub v: Option<Tensor>,
}

impl ReferenceAdamW {
    /// One step of `var` with gradient `grad`, learning rate `lr`, weight decay `wd` (matrices
    /// only), betas `b1`, `b2`, eps 1e-8.
    pub fn step(
        &mut self,
        var: &Var,
        grad: &Tensor,
        lr: f64,
        wd: f64,
        b1: f64,
        b2: f64,
    ) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        let m = match &self.m {
            Some(m) => ((m * b1)? + (grad * (1.0 - b1))?)?,
            None => (grad * (1.0 - b1))?,
        };
        let v = match &self.v {
            Some(v) => ((v * b2)? + (grad.sqr()? * (1.0 - b2))?)?,
            None => (grad.sqr()? * (1.0 - b2))?,
        };
        let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + 1e-8)?)?;
        let theta = var.as_tensor();
        let mut next = (theta - (update * lr)?)?;
        if var.rank() >= 2 && wd > 0.0 {
            next = (next - (theta * (lr * wd))?)?;
        }
        var.set(&next.detach())?;
        self.m = Some(m.detach());
        self.v = Some(v.detach());
        Ok(())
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
    fn fused_step_equals_the_formula_bit_for_bit() {
        // A matrix (decayed) of 200,000 values (several rayon chunks) and a vector (not
        // decayed), with gradients of every magnitude, zeros and negative zeros among them;
        // 6 steps at a changing learning rate.
        let dev = Device::Cpu;
        let n = 200_000usize;
        let mut x = 0x9e37_79b9u32;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x
        };
        let mut values = |len: usize| -> Vec<f32> {
            (0..len)
                .map(|i| match i % 11 {
                    0 => 0.0,
                    1 => -0.0,
                    _ => {
                        let r = next();
                        let mag = 10f32.powi((r % 13) as i32 - 8);
                        let sign = if r & 1 == 0 { 1.0 } else { -1.0 };
                        sign * mag * ((r >> 8) % 1000) as f32 / 997.0
                    }
                })
                .collect()
        };
        let w0 = Tensor::from_vec(values(n), (400, 500), &dev).expect("w");
        let b0 = Tensor::from_vec(values(300), 300, &dev).expect("b");
        let (w1, b1v) = (
            Var::from_tensor(&w0).expect("var"),
            Var::from_tensor(&b0).expect("var"),
        );
        let (w2, b2v) = (
            Var::from_tensor(&w0).expect("var"),
            Var::from_tensor(&b0).expect("var"),
        );
        let group = |w: &Var, b: &Var| ParamGroup {
            name: "g".into(),
            config: GroupConfig {
                lr: 3e-4,
                weight_decay: 0.05,
            },
            vars: vec![("w".into(), w.clone()), ("b".into(), b.clone())],
        };
        let mut fused = AdamW::new(vec![group(&w1, &b1v)], 0.9, 0.98);
        let mut fw = ReferenceAdamW::default();
        let mut fb = ReferenceAdamW::default();
        for step in 0..6 {
            let gw = Tensor::from_vec(values(n), (400, 500), &dev).expect("gw");
            let gb = Tensor::from_vec(values(300), 300, &dev).expect("gb");
            // Gradients for the fused optimiser: d/dθ of sum(θ ⊙ g) is g.
            let loss = (w1
                .as_tensor()
                .mul(&gw)
                .and_then(|t| t.sum_all())
                .expect("lw")
                + b1v
                    .as_tensor()
                    .mul(&gb)
                    .and_then(|t| t.sum_all())
                    .expect("lb"))
            .expect("loss");
            let grads = loss.backward().expect("grads");
            let scale = 0.5 + step as f64 * 0.1;
            fused.step(&grads, scale).expect("fused");
            fw.step(&w2, &gw, 3e-4 * scale, 0.05, 0.9, 0.98)
                .expect("reference");
            fb.step(&b2v, &gb, 3e-4 * scale, 0.05, 0.9, 0.98)
                .expect("reference");
        }
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().and_then(|t| t.to_vec1()).expect("values");
            v.into_iter().map(f32::to_bits).collect()
        };
        assert_eq!(bits(w1.as_tensor()), bits(w2.as_tensor()), "matrix");
        assert_eq!(bits(b1v.as_tensor()), bits(b2v.as_tensor()), "vector");
        let state = fused.state().expect("state");
        assert_eq!(
            bits(&state["m.w"]),
            bits(fw.m.as_ref().expect("m")),
            "first moment"
        );
        assert_eq!(
            bits(&state["v.w"]),
            bits(fw.v.as_ref().expect("v")),
            "second moment"
        );
        assert_eq!(
            bits(&state["v.b"]),
            bits(fb.v.as_ref().expect("v")),
            "vector moment"
        );
        // And the parameters moved (else equality would show nothing).
        assert_ne!(bits(w1.as_tensor()), bits(&w0));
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
        let saved_state = opt.state().expect("state");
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
        opt2.load_state(saved_state, 5).expect("load");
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
