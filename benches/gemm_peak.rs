//! The frame encoder against this CPU's matmul peak: oneDNN's f32, bf16, int8 and bf16x3 matmuls (the ones the
//! inference layers use) at the frame encoder's shapes (one 32-frame chunk at 112×84, 1,568
//! rows) and at a large square shape (the peak: the best of them), then the whole frame encoder in f32 and bf16
//! on the default model's weights if they are fetched (random weights otherwise), as GFLOP/s
//! and as a share of the peak, and the fused attention kernel alone at the same shape (its time
//! for the 12 layers as a share of the whole encoder's); last, the default model's temporal
//! encoder over 300 trajectories' frame tokens at several block sizes (rows per block of its
//! inference path, alternating) and its video projection (whole, and in blocks of 40 rows on
//! the weight's stored layout and on the layout `prepare_inference` gives it).
//! Run: `cargo bench --bench gemm_peak` (libdnnl2 installed).
use std::time::Instant;

use adapt2reward::config::{FrameEncoderConfig, Precision};
use adapt2reward::model::attention::attention_into;
use adapt2reward::model::attention_bf16;
use adapt2reward::model::frame_encoder::FrameEncoder;
use adapt2reward::model::onednn::{self, DnnlLinear, Dst, Epilogue, MatmulType, Src};
use adapt2reward::weights::CheckedWeights;
use candle_core::{DType, Device, Tensor};
use half::bf16;

/// Median seconds of `reps` runs after one warm-up.
fn median<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[reps / 2]
}

/// GFLOP/s of `m` × `k` × `n` through a oneDNN linear layer of type `ty`.
fn matmul_gflops(ty: MatmulType, m: usize, k: usize, n: usize, reps: usize) -> f64 {
    let dev = Device::Cpu;
    let w = Tensor::randn(0f32, 0.05, (n, k), &dev).expect("w");
    let b = Tensor::zeros(n, DType::F32, &dev).expect("b");
    let lin = DnnlLinear::new(&w, &b, ty, Epilogue::PLAIN).expect("linear");
    let x: Vec<f32> = (0..m * k).map(|i| ((i % 13) as f32 - 6.0) * 0.1).collect();
    let x16: Vec<bf16> = x.iter().map(|&v| bf16::from_f32(v)).collect();
    let mut y = vec![0f32; m * n];
    let s = median(reps, || {
        let src = match ty {
            // Int8 and bf16x3 layers take f32 and quantize or split it inside (counted in
            // the time; bf16x3's rate counts the f32 product's FLOPs, not its 3·K).
            MatmulType::F32 | MatmulType::Int8 | MatmulType::Bf16x3 => Src::F32(&x),
            MatmulType::Bf16 => Src::Bf16(&x16),
        };
        lin.run(src, m, Dst::F32(&mut y)).expect("run");
    });
    2.0 * (m * k * n) as f64 / s / 1e9
}

/// Multiply-adds ×2 of one frame: patch embedding, then per layer the four projections and
/// the two attention products.
fn flop_per_frame(cfg: &FrameEncoderConfig, tokens: usize) -> f64 {
    let (d, l, p) = (cfg.hidden_size, tokens, cfg.patch_size);
    let patch = 2 * (l - 1) * 3 * p * p * d;
    let proj = 2 * l * d * (3 * d + d + 2 * cfg.mlp_size);
    let attn = 2 * 2 * l * l * d;
    (patch + cfg.num_hidden_layers * (proj + attn)) as f64
}

fn main() {
    if let Err(why) = onednn::f32_support() {
        eprintln!("oneDNN unavailable: {why}");
        std::process::exit(1);
    }
    let bf16_ok = onednn::bf16_support().is_ok();
    // Int8 runs wherever oneDNN does (its rates include quantizing the inputs and finishing
    // the int32 sums).
    let types: Vec<MatmulType> = if bf16_ok {
        vec![
            MatmulType::F32,
            MatmulType::Bf16,
            MatmulType::Int8,
            MatmulType::Bf16x3,
        ]
    } else {
        vec![MatmulType::F32, MatmulType::Int8]
    };
    let mut peak = std::collections::HashMap::new();
    for &ty in &types {
        let mut best = matmul_gflops(ty, 2048, 2048, 2048, 5);
        println!("{ty:?} matmul 2048x2048x2048               {best:>8.0} GFLOP/s");
        for (k, n) in [(384, 1152), (384, 384), (384, 1536), (1536, 384)] {
            let g = matmul_gflops(ty, 1568, k, n, 20);
            println!("{ty:?} matmul 1568x{k}x{n:<5}                  {g:>8.0} GFLOP/s");
            best = best.max(g);
        }
        // The peak: the best rate any of these matmuls reached in this run.
        println!("{ty:?} matmul peak (best of the above)     {best:>8.0} GFLOP/s");
        peak.insert(format!("{ty:?}"), best);
    }
    // The whole frame encoder at 112×84, one chunk of 32 frames per forward.
    let dev = Device::Cpu;
    let cfg = FrameEncoderConfig::dinov2_small();
    let (h, w, frames) = (84usize, 112usize, 32usize);
    let path = adapt2reward::paths::backbones_dir().join("dinov2-small.safetensors");
    let real = path.is_file();
    println!(
        "frame encoder: {}",
        if real {
            "the DINOv2-S weights"
        } else {
            "zero weights (fetch the backbones for the real ones)"
        }
    );
    let load = || -> FrameEncoder {
        if real {
            CheckedWeights::open(&path)
                .and_then(|wt| wt.load(&dev, &[], |vb| FrameEncoder::load(&cfg, h, w, vb)))
                .expect("weights")
        } else {
            let vb = candle_nn::VarBuilder::zeros(DType::F32, &dev);
            FrameEncoder::load(&cfg, h, w, vb).expect("encoder")
        }
    };
    let images = Tensor::randn(0f32, 1.0, (frames, 3, h, w), &dev).expect("images");
    for &ty in &types {
        let mut enc = load();
        let precision = match ty {
            MatmulType::F32 => Precision::F32,
            MatmulType::Bf16 => Precision::Bf16,
            MatmulType::Int8 => Precision::Int8,
            MatmulType::Bf16x3 => Precision::Bf16x3,
        };
        enc.prepare_inference(precision).expect("prepare");
        let s = median(5, || {
            enc.forward(&images).expect("forward");
        });
        let flop = flop_per_frame(&cfg, enc.tokens_per_image()) * frames as f64;
        let g = flop / s / 1e9;
        let p = peak[&format!("{ty:?}")];
        println!(
            "{ty:?} frame encoder, {frames} frames at {w}x{h}   {:>8.0} GFLOP/s ({:.0}% of the matmul peak; {:.1} frames/s)",
            g,
            100.0 * g / p,
            frames as f64 / s
        );
        // The attention kernel alone, on the same chunk: [frames·L, 3·H·d] → [frames·L, H·d]
        // in the next matmul's input type, once per layer.
        let (l, heads, d) = (
            enc.tokens_per_image(),
            cfg.num_attention_heads,
            cfg.hidden_size,
        );
        let src: Vec<f32> = (0..frames * l * 3 * d)
            .map(|i| ((i % 29) as f32 - 14.0) * 0.02)
            .collect();
        let a = match ty {
            MatmulType::F32 | MatmulType::Int8 | MatmulType::Bf16x3 => {
                let mut dst = vec![0f32; frames * l * d];
                median(20, || attention_into(&src, &mut dst, frames, l, heads))
            }
            MatmulType::Bf16 => {
                let mut dst = vec![bf16::ZERO; frames * l * d];
                median(20, || attention_into(&src, &mut dst, frames, l, heads))
            }
        };
        if ty == MatmulType::Bf16 && attention_bf16::available() {
            // The bf16 path's own kernels (bf16 in and out), as the layers run them: on AMX
            // tiles where the CPU has them, and the AVX512-BF16 vector kernel.
            let src16: Vec<bf16> = src.iter().map(|&v| bf16::from_f32(v)).collect();
            let mut dst = vec![bf16::ZERO; frames * l * d];
            let kernels = [
                ("AMX tiles", attention_bf16::Bf16Attention::tiles()),
                (
                    "AVX512-BF16 vectors",
                    Some(attention_bf16::Bf16Attention::vector()),
                ),
            ];
            for (name, kernel) in kernels {
                let Some(kernel) = kernel else { continue };
                let b = median(20, || {
                    attention_bf16::attention_bf16_into(&src16, &mut dst, frames, l, heads, kernel)
                });
                println!(
                    "Bf16 attention, bf16 kernel on {name:<20} {:>8.0} GFLOP/s ({:.1} us per frame and layer; {:.2}x the f32 kernel)",
                    (2 * 2 * l * l * d * frames) as f64 / b / 1e9,
                    b / frames as f64 * 1e6,
                    a / b
                );
            }
            bf16_attention_encoders(load, &images, frames);
        }
        let layers = cfg.num_hidden_layers as f64;
        println!(
            "{ty:?} attention, {frames} frames x {l} tokens      {:>8.0} GFLOP/s ({:.1} us per frame and layer; {:.0}% of the encoder's time)",
            (2 * 2 * l * l * d * frames) as f64 / a / 1e9,
            a / frames as f64 * 1e6,
            100.0 * a * layers / s
        );
    }
    // The temporal encoder has no int8 path (it stays f32 beside an int8 frame encoder).
    let temporal_types: Vec<MatmulType> = types
        .iter()
        .copied()
        .filter(|&t| t != MatmulType::Int8)
        .collect();
    temporal_blocks(&dev, &temporal_types);
}

/// The bf16 frame encoder with its bf16 attention kernel (on AMX tiles where the CPU has them),
/// with the AVX512-BF16 vector kernel and with the f32 attention kernel (each encoder prepared
/// under `A2R_BF16_ATTENTION` unset, `vector` and `0`: the layers choose their kernel then),
/// alternating, medians of 3 rounds of 3.
fn bf16_attention_encoders(load: impl Fn() -> FrameEncoder, images: &Tensor, frames: usize) {
    // The bench is single-threaded here: nothing else reads the environment meanwhile.
    let encoders: Vec<FrameEncoder> = [None, Some("vector"), Some("0")]
        .into_iter()
        .map(|knob| {
            match knob {
                Some(v) => std::env::set_var("A2R_BF16_ATTENTION", v),
                None => std::env::remove_var("A2R_BF16_ATTENTION"),
            }
            let mut enc = load();
            enc.prepare_inference(Precision::Bf16).expect("prepare");
            enc
        })
        .collect();
    std::env::remove_var("A2R_BF16_ATTENTION");
    let mut t = [Vec::new(), Vec::new(), Vec::new()];
    for _ in 0..3 {
        for (times, enc) in t.iter_mut().zip(&encoders) {
            times.push(median(3, || {
                enc.forward(images).expect("forward");
            }));
        }
    }
    for v in &mut t {
        v.sort_by(f64::total_cmp);
    }
    let fps = |v: &Vec<f64>| frames as f64 / v[1];
    println!(
        "Bf16 frame encoder: bf16 attention {:.1} frames/s (tiles where the CPU has them), vector bf16 attention {:.1}, f32 attention {:.1} ({:.3}x and {:.3}x the f32 attention's)",
        fps(&t[0]),
        fps(&t[1]),
        fps(&t[2]),
        t[2][1] / t[0][1],
        t[2][1] / t[1][1]
    );
}

/// The temporal encoder's inference path over 300 trajectories of the default model at several
/// block sizes, alternating (medians of 3 rounds), then the video projection.
fn temporal_blocks(dev: &Device, types: &[MatmulType]) {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/adapt2reward-metaworld");
    let search = [adapt2reward::paths::backbones_dir()];
    for &ty in types {
        let mut model = match adapt2reward::load_model(&dir, &search, dev) {
            Ok(m) => m.model,
            Err(e) => {
                println!("temporal encoder: default model not loadable ({e}); fetch the backbones");
                return;
            }
        };
        let precision = match ty {
            MatmulType::F32 | MatmulType::Int8 => Precision::F32,
            MatmulType::Bf16 => Precision::Bf16,
            MatmulType::Bf16x3 => Precision::Bf16x3,
        };
        model.prepare_inference(precision).expect("prepare");
        let temporal = &model.adapter.temporal;
        let (n, t) = (300usize, model.config.frames);
        let p = model.config.temporal.positions_per_frame();
        let d = model.config.frame_encoder.hidden_size;
        let tokens = Tensor::randn(0f32, 1.0, (n, t, p, d), dev).expect("tokens");
        let rows = [512usize, 1024, 2048, 4096, n * t * p];
        let mut times: Vec<Vec<f64>> = vec![Vec::new(); rows.len()];
        temporal.forward_inference(&tokens, None).expect("warm-up");
        for _ in 0..3 {
            for (i, &r) in rows.iter().enumerate() {
                let block = (r / (t * p)).max(1);
                let s = Instant::now();
                temporal
                    .forward_inference(&tokens, Some(block))
                    .expect("temporal");
                times[i].push(s.elapsed().as_secs_f64());
            }
        }
        // 2 FLOPs per multiply-add of the four projections (12·D² per row and layer).
        let layers = model.config.temporal.num_layers as f64;
        let flop = 2.0 * 12.0 * (d * d) as f64 * (n * t * p) as f64 * layers;
        for (i, &r) in rows.iter().enumerate() {
            times[i].sort_by(f64::total_cmp);
            let label = if r == n * t * p {
                "all at once".to_string()
            } else {
                format!("{r} rows")
            };
            println!(
                "{ty:?} temporal encoder, {n} trajectories x {t} frames x {p} positions, {label:<12} {:>7.3} s ({:>5.0} GFLOP/s)",
                times[i][1],
                flop / times[i][1] / 1e9
            );
        }
        let v = temporal.forward_inference(&tokens, None).expect("temporal");
        let s = median(3, || {
            candle_nn::Module::forward(&model.adapter.video_proj, &v).expect("projection");
        });
        println!(
            "video projection [{n}x{}] -> {}           {s:>8.3} s",
            v.dim(1).expect("dim"),
            model.config.embed_dim
        );
        // In blocks of 40 rows (`score_batch`'s temporal blocks at one view): candle's Linear
        // on the weight as checkpoints store it (a contiguous [E, K] matrix, whose transpose
        // its matmul repacks on every call), against the layout `prepare_inference` leaves in
        // the adapter (`transpose_storage`: the transpose of a contiguous [K, E] matrix).
        let proj = &model.adapter.video_proj;
        let stored_layout = candle_nn::Linear::new(
            proj.weight().contiguous().expect("contiguous"),
            proj.bias().cloned(),
        );
        let in_blocks = |f: &dyn Fn(&Tensor)| {
            for b in (0..n).step_by(40) {
                f(&v.narrow(0, b, 40.min(n - b)).expect("block"));
            }
        };
        let stored = median(3, || {
            in_blocks(&|x| {
                candle_nn::Module::forward(&stored_layout, x).expect("projection");
            })
        });
        let laid_out = median(3, || {
            in_blocks(&|x| {
                candle_nn::Module::forward(proj, x).expect("projection");
            })
        });
        println!(
            "video projection in blocks of 40 rows: stored layout {stored:.3} s, transposed layout {laid_out:.3} s ({:.2}x)",
            stored / laid_out
        );
    }
}
