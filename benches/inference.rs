//! Inference benchmarks on this CPU: the frame encoder's pieces (matmul, GELU, softmax,
//! LayerNorm at the shapes of one 32-frame chunk at 168×112) and a full frame-encoder forward
//! with the real DINOv2-S weights if they are fetched (random weights otherwise).
//! Run: `cargo bench --bench inference`.
use std::time::Instant;

use adapt2reward::config::FrameEncoderConfig;
use adapt2reward::model::frame_encoder::FrameEncoder;
use adapt2reward::model::layers::gelu_erf;
use adapt2reward::weights::CheckedWeights;
use candle_core::{DType, Device, Tensor};

fn time<F: FnMut() -> candle_core::Result<Tensor>>(name: &str, reps: usize, mut f: F) {
    let _ = f().expect("warm-up");
    let t = Instant::now();
    for _ in 0..reps {
        let _ = f().expect("run");
    }
    println!(
        "{name:<48} {:>9.2} ms",
        t.elapsed().as_secs_f64() * 1e3 / reps as f64
    );
}

fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let (frames, tokens, d, mlp) = (32usize, 97usize, 384usize, 1536usize);
    let rows = frames * tokens;
    let x = Tensor::randn(0f32, 1.0, (rows, d), &dev)?;
    let w1 = Tensor::randn(0f32, 0.05, (mlp, d), &dev)?;
    let h = Tensor::randn(0f32, 1.0, (rows, mlp), &dev)?;
    time("matmul [3104x384]·[384x1536]", 10, || x.matmul(&w1.t()?));
    time("candle gelu_erf [3104x1536]", 10, || h.gelu_erf());
    time("adapt2reward gelu_erf [3104x1536]", 10, || gelu_erf(&h));
    time("candle gelu (tanh) [3104x1536]", 10, || h.gelu());
    let bias = Tensor::randn(0f32, 1.0, mlp, &dev)?;
    time("broadcast_add bias [3104x1536]", 10, || {
        h.broadcast_add(&bias)
    });
    time("add residual [3104x384]", 10, || &x + &x);
    let q = Tensor::randn(0f32, 1.0, (frames, tokens, 6, 64), &dev)?;
    time("split heads transpose+contiguous [32x97x6x64]", 10, || {
        q.transpose(1, 2)?.contiguous()
    });
    let qh = q.transpose(1, 2)?.contiguous()?;
    time("attention scores q·kᵀ [32x6x97x64]", 10, || {
        qh.matmul(&qh.t()?)
    });
    let s = Tensor::randn(0f32, 1.0, (frames, 6, tokens, tokens), &dev)?;
    time("softmax_last_dim [32x6x97x97]", 10, || {
        candle_nn::ops::softmax_last_dim(&s)
    });
    let g = Tensor::ones(d, DType::F32, &dev)?;
    let b = Tensor::zeros(d, DType::F32, &dev)?;
    time("layer_norm [3104x384]", 10, || {
        candle_nn::ops::layer_norm(&x, &g, &b, 1e-6)
    });

    let path = adapt2reward::paths::backbones_dir().join("dinov2-small.safetensors");
    let cfg = FrameEncoderConfig::dinov2_small();
    let enc = if path.is_file() {
        CheckedWeights::open(&path)
            .and_then(|w| w.load(&dev, &[], |vb| FrameEncoder::load(&cfg, 112, 168, vb)))
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?
    } else {
        let vb = candle_nn::VarBuilder::zeros(DType::F32, &dev);
        FrameEncoder::load(&cfg, 112, 168, vb)?
    };
    let imgs = Tensor::randn(0f32, 1.0, (frames, 3, 112, 168), &dev)?;
    let t = Instant::now();
    let reps = 3;
    for _ in 0..reps {
        let _ = enc.forward(&imgs)?;
    }
    let per = t.elapsed().as_secs_f64() / reps as f64;
    println!(
        "{:<48} {:>9.2} ms ({:.1} frames/s)",
        "frame encoder forward, 32 frames at 168x112",
        per * 1e3,
        frames as f64 / per
    );
    Ok(())
}
