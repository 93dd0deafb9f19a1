//! DINOv2 ViT frame encoder on the HF `Dinov2Model` names (`embeddings.*`, `encoder.layer.N.*`,
//! `layernorm.*`), at a configurable (also non-square) image size: the position grid is
//! bicubic-resized once at load, as HF/ONNX do (cubic a = -0.75, half-pixel centres).
use std::sync::Arc;

use candle_core::{Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};

use super::attention::fused_attention;
use super::kernels::layer_norm_into;
use super::layers::{gelu_erf, layer_norm, linear, weight_and_bias, LayerNorm, SelfAttention};
use super::onednn::{
    run_layers, run_layers_on, DnnlLinear, Dst, Epilogue, LayerWeights, MatmulType, OnednnLayer,
    Src,
};
use super::parallel::for_each_chunk_mut;
use crate::config::{FrameEncoderConfig, Precision};

#[derive(Debug, Clone)]
struct Layer {
    norm1: LayerNorm,
    attention: SelfAttention,
    layer_scale1: Tensor,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    layer_scale2: Tensor,
}

impl Layer {
    fn load(cfg: &FrameEncoderConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let eps = cfg.layer_norm_eps;
        Ok(Self {
            norm1: layer_norm(d, eps, vb.pp("norm1"))?,
            attention: SelfAttention::load(
                d,
                cfg.num_attention_heads,
                vb.pp("attention").pp("attention"),
                vb.pp("attention").pp("output").pp("dense"),
            )?,
            layer_scale1: vb.pp("layer_scale1").get(d, "lambda1")?,
            norm2: layer_norm(d, eps, vb.pp("norm2"))?,
            fc1: linear(d, cfg.mlp_size, vb.pp("mlp").pp("fc1"))?,
            fc2: linear(cfg.mlp_size, d, vb.pp("mlp").pp("fc2"))?,
            layer_scale2: vb.pp("layer_scale2").get(d, "lambda1")?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let a = self.attention.forward(&self.norm1.forward(x)?, None)?;
        let x = (x + a.broadcast_mul(&self.layer_scale1)?)?;
        let h = gelu_erf(&self.fc1.forward(&self.norm2.forward(&x)?)?)?;
        let m = self.fc2.forward(&h)?;
        x + m.broadcast_mul(&self.layer_scale2)?
    }
}

/// A layer's weights rewritten for inference (the same output as [`Layer`]): one QKV matmul
/// instead of three, the 1/√d score scale folded into the query weights, the layer scales folded
/// into the output and fc2 weights.
fn inference_weights(layer: &Layer) -> Result<LayerWeights> {
    let scaled = |l: &Linear, s: &Tensor| -> Result<(Tensor, Tensor)> {
        let (w, b) = weight_and_bias(l)?;
        Ok((w.broadcast_mul(&s.unsqueeze(1)?)?, (b * s)?))
    };
    Ok(LayerWeights {
        norm1: layer.norm1.params_owned(),
        qkv: layer.attention.fused_qkv()?,
        out: scaled(layer.attention.output(), &layer.layer_scale1)?,
        norm2: layer.norm2.params_owned(),
        fc1: weight_and_bias(&layer.fc1)?,
        fc2: scaled(&layer.fc2, &layer.layer_scale2)?,
        eps: layer.norm1.params().2,
        heads: layer.attention.heads().0,
    })
}

/// A layer rewritten for inference on candle's f32 ops (where oneDNN is missing), with the
/// same output as [`Layer`]: [`inference_weights`] and the fused attention kernel.
#[derive(Debug, Clone)]
struct InferenceLayer {
    norm1: LayerNorm,
    qkv: Linear,
    out: Linear,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

impl InferenceLayer {
    fn new(layer: &Layer) -> Result<Self> {
        let w = inference_weights(layer)?;
        let lin = |(w, b): (Tensor, Tensor)| Linear::new(w, Some(b));
        Ok(Self {
            norm1: layer.norm1.clone(),
            qkv: lin(w.qkv),
            out: lin(w.out),
            norm2: layer.norm2.clone(),
            fc1: lin(w.fc1),
            fc2: lin(w.fc2),
            heads: w.heads,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let qkv = self.qkv.forward(&self.norm1.forward(x)?)?;
        let ctx = fused_attention(&qkv, self.heads)?;
        let x = (x + self.out.forward(&ctx)?)?;
        let h = gelu_erf(&self.fc1.forward(&self.norm2.forward(&x)?)?)?;
        x + self.fc2.forward(&h)?
    }
}

/// The layers every forward uses after [`FrameEncoder::prepare_inference`].
#[derive(Debug, Clone)]
enum Inference {
    /// candle's f32 ops (no oneDNN here).
    Candle(Vec<InferenceLayer>),
    /// oneDNN matmuls with fused epilogues on raw buffers, in f32 or bf16.
    Onednn(Arc<OnednnEncoder>),
}

/// The whole encoder on raw buffers: the patch embedding as a oneDNN f32 matmul (bias fused),
/// the class token and positions added in one pass, the layers, the final LayerNorm.
#[derive(Debug)]
struct OnednnEncoder {
    layers: Vec<OnednnLayer>,
    patch: DnnlLinear,
    /// [D] class token and [(1 + P) · D] positions.
    cls: Vec<f32>,
    position: Vec<f32>,
    norm: (Vec<f32>, Vec<f32>, f32),
}

/// The frame encoder: images [B, 3, H, W] (normalised) → tokens [B, 1 + P, D] (CLS first).
#[derive(Debug, Clone)]
pub struct FrameEncoder {
    /// Set by [`FrameEncoder::prepare_inference`]: the layers used by every forward from then on.
    inference: Option<(Precision, Inference)>,
    patch_weight: Tensor,
    patch_bias: Tensor,
    cls_token: Tensor,
    position: Tensor,
    layers: Vec<Layer>,
    layernorm: LayerNorm,
    patch: usize,
    grid_h: usize,
    grid_w: usize,
    hidden: usize,
}

impl FrameEncoder {
    /// Loads the encoder for images of `image_height` × `image_width` pixels.
    pub fn load(
        cfg: &FrameEncoderConfig,
        image_height: usize,
        image_width: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let d = cfg.hidden_size;
        let p = cfg.patch_size;
        let emb = vb.pp("embeddings");
        let proj = emb.pp("patch_embeddings").pp("projection");
        let patch_weight = proj.get((d, 3, p, p), "weight")?.reshape((d, 3 * p * p))?;
        let patch_bias = proj.get(d, "bias")?;
        let cls_token = emb.get((1, 1, d), "cls_token")?;
        let g = cfg.position_grid;
        let pos = emb.get((1, 1 + g * g, d), "position_embeddings")?;
        let (grid_h, grid_w) = (image_height / p, image_width / p);
        let position = resize_position_embeddings(&pos, g, grid_h, grid_w)?;
        let enc = vb.pp("encoder").pp("layer");
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| Layer::load(cfg, enc.pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let layernorm = layer_norm(d, cfg.layer_norm_eps, vb.pp("layernorm"))?;
        Ok(Self {
            inference: None,
            patch_weight,
            patch_bias,
            cls_token,
            position,
            layers,
            layernorm,
            patch: p,
            grid_h,
            grid_w,
            hidden: d,
        })
    }

    /// Tokens per image (CLS + patches).
    pub fn tokens_per_image(&self) -> usize {
        1 + self.grid_h * self.grid_w
    }

    pub fn hidden_size(&self) -> usize {
        self.hidden
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// [B, 3, H, W] of this encoder's size (whole patches), or an error naming both shapes.
    fn check_images(&self, images: &Tensor) -> Result<(usize, usize, usize, usize)> {
        let (b, c, h, w) = images.dims4()?;
        let p = self.patch;
        if h / p != self.grid_h || w / p != self.grid_w || c != 3 {
            candle_core::bail!(
                "frame encoder expects [B, 3, {}, {}], got {:?}",
                self.grid_h * p,
                self.grid_w * p,
                images.dims()
            );
        }
        Ok((b, c, h, w))
    }

    fn patchify(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = self.check_images(images)?;
        let p = self.patch;
        let (gh, gw) = (h / p, w / p);
        let patches = images
            .reshape((b, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * gh * gw, c * p * p))?;
        let emb = patches
            .matmul(&self.patch_weight.t()?)?
            .broadcast_add(&self.patch_bias)?;
        emb.reshape((b, gh * gw, self.hidden))
    }

    /// The embeddings (CLS + patches + positions) before the transformer.
    fn embed(&self, images: &Tensor) -> Result<Tensor> {
        let b = images.dim(0)?;
        let patches = self.patchify(images)?;
        let cls = self.cls_token.broadcast_as((b, 1, self.hidden))?;
        Tensor::cat(&[&cls, &patches], 1)?.broadcast_add(&self.position)
    }

    /// Switches every later forward to layers rewritten for inference at `precision` (no
    /// gradients reach the weights from then on: never call it on a model being trained):
    /// oneDNN's matmuls with fused epilogues where the library is here (bf16 needs it and the
    /// CPU's bf16 units: see [`super::onednn::bf16_support`]), candle's f32 ops otherwise.
    /// Fails if `precision` cannot run on this machine.
    pub fn prepare_inference(&mut self, precision: Precision) -> Result<()> {
        let onednn = |ty: MatmulType| -> Result<Inference> {
            let msg = candle_core::Error::Msg;
            // Layers an int8 encoder keeps in f32 (a measurement knob; none by default).
            let kept = &super::onednn::int8_knobs().f32_layers;
            let layers = self
                .layers
                .iter()
                .enumerate()
                .map(|(i, l)| {
                    let ty = if ty == MatmulType::Int8 && kept.contains(&i) {
                        MatmulType::F32
                    } else {
                        ty
                    };
                    OnednnLayer::new(&inference_weights(l)?, ty).map_err(msg)
                })
                .collect::<Result<Vec<_>>>()?;
            let patch = DnnlLinear::new(
                &self.patch_weight,
                &self.patch_bias,
                MatmulType::F32,
                Epilogue::PLAIN,
            )
            .map_err(msg)?;
            let (nw, nb, eps) = self.layernorm.params();
            Ok(Inference::Onednn(Arc::new(OnednnEncoder {
                layers,
                patch,
                cls: self.cls_token.flatten_all()?.to_vec1()?,
                position: self.position.flatten_all()?.to_vec1()?,
                norm: (
                    nw.flatten_all()?.to_vec1()?,
                    nb.flatten_all()?.to_vec1()?,
                    eps as f32,
                ),
            })))
        };
        let inference = match precision {
            Precision::Bf16 => {
                super::onednn::bf16_support().map_err(candle_core::Error::Msg)?;
                onednn(MatmulType::Bf16)?
            }
            Precision::Bf16x3 => {
                super::onednn::bf16_support().map_err(candle_core::Error::Msg)?;
                onednn(MatmulType::Bf16x3)?
            }
            Precision::Int8 => {
                super::onednn::f32_support().map_err(candle_core::Error::Msg)?;
                onednn(MatmulType::Int8)?
            }
            Precision::F32 if super::onednn::f32_support().is_ok() => onednn(MatmulType::F32)?,
            Precision::F32 => Inference::Candle(
                self.layers
                    .iter()
                    .map(InferenceLayer::new)
                    .collect::<Result<Vec<_>>>()?,
            ),
        };
        self.inference = Some((precision, inference));
        Ok(())
    }

    /// The precision of the inference layers, if [`Self::prepare_inference`] ran.
    pub fn precision(&self) -> Option<Precision> {
        self.inference.as_ref().map(|(p, _)| *p)
    }

    /// What runs the inference layers: `oneDNN <kernel>` or `candle`; None before
    /// [`Self::prepare_inference`].
    pub fn inference_backend(&self) -> Option<String> {
        self.inference.as_ref().map(|(_, i)| match i {
            Inference::Candle(_) => "candle".to_string(),
            Inference::Onednn(e) => format!(
                "oneDNN {}",
                e.layers
                    .first()
                    .map_or("(no layers)", |l| l.implementation())
            ),
        })
    }

    fn run_layers(&self, mut x: Tensor, range: std::ops::Range<usize>) -> Result<Tensor> {
        match &self.inference {
            Some((_, Inference::Onednn(e))) => x = run_layers_on(&e.layers[range], &x)?,
            Some((_, Inference::Candle(layers))) => {
                for layer in &layers[range] {
                    x = layer.forward(&x)?;
                }
            }
            None => {
                for layer in &self.layers[range] {
                    x = layer.forward(&x)?;
                }
            }
        }
        Ok(x)
    }

    /// Runs the first `split` layers (or all of them) and returns the hidden state.
    pub fn forward_until(&self, images: &Tensor, split: usize) -> Result<Tensor> {
        let split = split.min(self.layers.len());
        self.run_layers(self.embed(images)?, 0..split)
    }

    /// Continues from `forward_until(.., split)` through the rest and the final LayerNorm.
    pub fn forward_from(&self, hidden: &Tensor, split: usize) -> Result<Tensor> {
        let split = split.min(self.layers.len());
        let x = self.run_layers(hidden.clone(), split..self.layers.len())?;
        self.layernorm.forward(&x)
    }

    /// Full forward: [B, 3, H, W] → [B, 1 + P, D] after the final LayerNorm.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        if let Some((_, Inference::Onednn(e))) = &self.inference {
            if images.device().is_cpu() {
                return self.forward_onednn(images, e);
            }
        }
        let x = self.forward_until(images, self.layers.len())?;
        self.layernorm.forward(&x)
    }

    /// [`Self::forward`] on raw buffers from the images to the final LayerNorm.
    fn forward_onednn(&self, images: &Tensor, e: &OnednnEncoder) -> Result<Tensor> {
        let (b, c, h, w) = self.check_images(images)?;
        let (p, gh, gw) = (self.patch, self.grid_h, self.grid_w);
        let img: Vec<f32> = images.flatten_all()?.to_vec1()?;
        let (np, d, k) = (gh * gw, self.hidden, c * p * p);
        // Patches [B·P, 3·p·p] in (channel, row, column) order, as the projection's weights.
        let mut patches = vec![0f32; b * np * k];
        for_each_chunk_mut(&mut patches, k, &|i, out| {
            let (f, q) = (i / np, i % np);
            let (gy, gx) = (q / gw, q % gw);
            for ch in 0..c {
                for y in 0..p {
                    let row = ((f * c + ch) * h + gy * p + y) * w + gx * p;
                    out[(ch * p + y) * p..][..p].copy_from_slice(&img[row..row + p]);
                }
            }
        });
        let mut emb = vec![0f32; b * np * d];
        e.patch
            .run(Src::F32(&patches), b * np, Dst::F32(&mut emb))
            .map_err(candle_core::Error::Msg)?;
        // [B, 1 + P, D]: the class token, then the patches, each plus its position.
        let l = 1 + np;
        let mut x = vec![0f32; b * l * d];
        for_each_chunk_mut(&mut x, l * d, &|f, frame| {
            for (t, row) in frame.chunks_exact_mut(d).enumerate() {
                let src = if t == 0 {
                    &e.cls[..]
                } else {
                    &emb[(f * np + t - 1) * d..][..d]
                };
                for ((o, &s), &q) in row.iter_mut().zip(src).zip(&e.position[t * d..]) {
                    *o = s + q;
                }
            }
        });
        run_layers(&e.layers, &mut x, b, l).map_err(candle_core::Error::Msg)?;
        let mut out = vec![0f32; x.len()];
        layer_norm_into(&x, &e.norm.0, &e.norm.1, e.norm.2, &mut out);
        Tensor::from_vec(out, (b, l, d), images.device())
    }
}

/// Cubic convolution weights (a = -0.75) for the 4 taps at offsets -1, 0, 1, 2 of `t`.
fn cubic_weights(t: f64) -> [f64; 4] {
    let a = -0.75;
    let w = |x: f64| {
        let x = x.abs();
        if x <= 1.0 {
            ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
        } else if x < 2.0 {
            (((x - 5.0) * x + 8.0) * x - 4.0) * a
        } else {
            0.0
        }
    };
    [w(1.0 + t), w(t), w(1.0 - t), w(2.0 - t)]
}

/// 1-D resampling plan: for each output index, 4 (clamped source index, weight) taps, as the
/// ONNX `Resize` op computes them (cubic, half_pixel, sizes given, exclude_outside = 0).
fn cubic_plan(input: usize, output: usize) -> Vec<[(usize, f64); 4]> {
    let scale = output as f64 / input as f64;
    (0..output)
        .map(|o| {
            let x = (o as f64 + 0.5) / scale - 0.5;
            let x0 = x.floor();
            let ws = cubic_weights(x - x0);
            let mut taps = [(0usize, 0.0f64); 4];
            for (k, tap) in taps.iter_mut().enumerate() {
                let idx = (x0 as i64 - 1 + k as i64).clamp(0, input as i64 - 1) as usize;
                *tap = (idx, ws[k]);
            }
            taps
        })
        .collect()
}

/// Bicubic resize of an [H, W, C] row-major grid to [out_h, out_w, C].
pub fn resize_bicubic(
    src: &[f32],
    in_h: usize,
    in_w: usize,
    c: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f32> {
    let plan_w = cubic_plan(in_w, out_w);
    let plan_h = cubic_plan(in_h, out_h);
    // Along W first: [in_h, out_w, c].
    let mut tmp = vec![0f64; in_h * out_w * c];
    for y in 0..in_h {
        for (ox, taps) in plan_w.iter().enumerate() {
            let dst = &mut tmp[(y * out_w + ox) * c..(y * out_w + ox + 1) * c];
            for &(ix, w) in taps {
                let s = &src[(y * in_w + ix) * c..(y * in_w + ix + 1) * c];
                for (d, &v) in dst.iter_mut().zip(s) {
                    *d += w * v as f64;
                }
            }
        }
    }
    let mut out = vec![0f32; out_h * out_w * c];
    for (oy, taps) in plan_h.iter().enumerate() {
        for ox in 0..out_w {
            let dst = &mut out[(oy * out_w + ox) * c..(oy * out_w + ox + 1) * c];
            let mut acc = vec![0f64; c];
            for &(iy, w) in taps {
                let s = &tmp[(iy * out_w + ox) * c..(iy * out_w + ox + 1) * c];
                for (a, &v) in acc.iter_mut().zip(s) {
                    *a += w * v;
                }
            }
            for (d, a) in dst.iter_mut().zip(acc) {
                *d = a as f32;
            }
        }
    }
    out
}

/// [1, 1 + g², D] → [1, 1 + gh·gw, D], the grid resized bicubically (identity when equal).
fn resize_position_embeddings(pos: &Tensor, g: usize, gh: usize, gw: usize) -> Result<Tensor> {
    if gh == g && gw == g {
        return Ok(pos.clone());
    }
    let d = pos.dim(2)?;
    let cls = pos.narrow(1, 0, 1)?;
    let grid: Vec<f32> = pos.narrow(1, 1, g * g)?.flatten_all()?.to_vec1()?;
    let resized = resize_bicubic(&grid, g, g, d, gh, gw);
    let grid = Tensor::from_vec(resized, (1, gh * gw, d), pos.device())?;
    Tensor::cat(&[&cls, &grid], 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_weights_sum_to_one() {
        for t in [0.0, 0.25, 0.5, 0.9] {
            let s: f64 = cubic_weights(t).iter().sum();
            assert!((s - 1.0).abs() < 1e-12);
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn bicubic_identity_and_constant() {
        let src: Vec<f32> = (0..12).map(|v| v as f32).collect();
        assert_eq!(resize_bicubic(&src, 3, 4, 1, 3, 4), src);
        let constant = vec![2.5f32; 5 * 5 * 2];
        for v in resize_bicubic(&constant, 5, 5, 2, 3, 7) {
            assert!((v - 2.5).abs() < 1e-5);
        }
    }

    #[test]
    fn bicubic_linear_ramp_is_preserved_inside() {
        // A linear ramp is reproduced exactly by cubic convolution away from the borders.
        let (h, w) = (1usize, 16usize);
        let src: Vec<f32> = (0..w).map(|x| x as f32).collect();
        let out = resize_bicubic(&src, h, w, 1, 1, 8);
        // half-pixel: output o maps to 2o + 0.5
        for (o, v) in out.iter().enumerate().skip(1).take(6) {
            assert!((v - (2.0 * o as f32 + 0.5)).abs() < 1e-4, "{o}: {v}");
        }
    }
}
