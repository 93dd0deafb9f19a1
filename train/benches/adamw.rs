//! The optimiser step on the 8x6 default's adapter shapes: the fused one-pass AdamW
//! (`optim::AdamW::step`) against the whole-tensor formula it replaced
//! (`optim::ReferenceAdamW`), alternating, median of 5; the two give the same bits
//! (`optim::tests::fused_step_equals_the_formula_bit_for_bit`).
//! `cargo bench -p adapt2reward-train --bench adamw`
use std::time::Instant;

use adapt2reward::weights::load_tensors;
use adapt2reward_train::optim::{AdamW, GroupConfig, ParamGroup, ReferenceAdamW};
use candle_core::{Device, Tensor, Var};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    // The committed default's adapter: its shapes (a 76,800 x 256 video projection, the
    // temporal encoder, prompts), its values as the parameters and (scaled) as the gradients.
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/adapt2reward-metaworld/adapter.safetensors");
    let tensors = load_tensors(&path)?;
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let values: usize = tensors.values().map(|t| t.elem_count()).sum();
    let params = || -> anyhow::Result<Vec<(String, Var)>> {
        names
            .iter()
            .map(|n| Ok(((*n).clone(), Var::from_tensor(&tensors[*n])?)))
            .collect()
    };
    let fused_vars = params()?;
    let ref_vars = params()?;
    let grads: Vec<Tensor> = names
        .iter()
        .map(|n| (&tensors[*n] * 1e-3).map_err(anyhow::Error::from))
        .collect::<anyhow::Result<_>>()?;
    let group = ParamGroup {
        name: "adapter".into(),
        config: GroupConfig {
            lr: 1e-4,
            weight_decay: 0.05,
        },
        vars: fused_vars.clone(),
    };
    let mut fused = AdamW::new(vec![group], 0.9, 0.98);
    let mut reference: Vec<ReferenceAdamW> = names.iter().map(|_| Default::default()).collect();
    // The fused step takes a GradStore: the gradient of sum(θ ⊙ g) is g.
    let mut loss = Tensor::zeros((), candle_core::DType::F32, &dev)?;
    for ((_, v), g) in fused_vars.iter().zip(&grads) {
        loss = (loss + v.as_tensor().mul(g)?.sum_all()?)?;
    }
    let store = loss.backward()?;
    let (mut tf, mut tr) = (Vec::new(), Vec::new());
    for _ in 0..5 {
        let s = Instant::now();
        fused.step(&store, 1.0)?;
        tf.push(s.elapsed().as_secs_f64());
        let s = Instant::now();
        for (((_, v), g), r) in ref_vars.iter().zip(&grads).zip(&mut reference) {
            r.step(v, g, 1e-4, 0.05, 0.9, 0.98)?;
        }
        tr.push(s.elapsed().as_secs_f64());
    }
    let (f, r) = (median(tf), median(tr));
    println!(
        "AdamW step over {} tensors, {values} values: fused {:.1} ms, formula {:.1} ms ({:.1}x)",
        names.len(),
        f * 1e3,
        r * 1e3,
        r / f
    );
    Ok(())
}
