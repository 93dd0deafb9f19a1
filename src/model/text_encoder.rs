//! BERT text encoder (MiniLM-L6) on the HF names, with a forward that takes input embeddings
//! so that failure-prompt tokens can be spliced in after [CLS], and a WordPiece tokenizer.
use std::path::Path;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{Embedding, Linear, Module, VarBuilder};

use super::layers::{gelu_erf, layer_norm, linear, LayerNorm, SelfAttention};
use crate::config::{TextEncoderConfig, TextPooling};

/// Keys in shipped BERT checkpoints that the encoder knowingly does not use.
pub const IGNORED_KEYS: &[&str] = &[
    "embeddings.position_ids",
    "pooler.dense.weight",
    "pooler.dense.bias",
];

#[derive(Debug, Clone)]
struct Layer {
    attention: SelfAttention,
    attention_norm: LayerNorm,
    intermediate: Linear,
    output: Linear,
    output_norm: LayerNorm,
}

impl Layer {
    fn load(cfg: &TextEncoderConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let att = vb.pp("attention");
        Ok(Self {
            attention: SelfAttention::load(
                d,
                cfg.num_attention_heads,
                att.pp("self"),
                att.pp("output").pp("dense"),
            )?,
            attention_norm: layer_norm(d, cfg.layer_norm_eps, att.pp("output").pp("LayerNorm"))?,
            intermediate: linear(d, cfg.intermediate_size, vb.pp("intermediate").pp("dense"))?,
            output: linear(cfg.intermediate_size, d, vb.pp("output").pp("dense"))?,
            output_norm: layer_norm(d, cfg.layer_norm_eps, vb.pp("output").pp("LayerNorm"))?,
        })
    }

    fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let a = self.attention.forward(x, mask)?;
        let x = self.attention_norm.forward(&(x + a)?)?;
        let h = gelu_erf(&self.intermediate.forward(&x)?)?;
        let o = self.output.forward(&h)?;
        self.output_norm.forward(&(x + o)?)
    }
}

/// The BERT encoder.
#[derive(Debug, Clone)]
pub struct TextEncoder {
    word_embeddings: Embedding,
    position_embeddings: Embedding,
    token_type_embeddings: Embedding,
    embeddings_norm: LayerNorm,
    layers: Vec<Layer>,
    hidden: usize,
    max_positions: usize,
}

impl TextEncoder {
    pub fn load(cfg: &TextEncoderConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let emb = vb.pp("embeddings");
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| Layer::load(cfg, vb.pp("encoder").pp("layer").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            word_embeddings: candle_nn::embedding(cfg.vocab_size, d, emb.pp("word_embeddings"))?,
            position_embeddings: candle_nn::embedding(
                cfg.max_position_embeddings,
                d,
                emb.pp("position_embeddings"),
            )?,
            token_type_embeddings: candle_nn::embedding(
                cfg.type_vocab_size,
                d,
                emb.pp("token_type_embeddings"),
            )?,
            embeddings_norm: layer_norm(d, cfg.layer_norm_eps, emb.pp("LayerNorm"))?,
            layers,
            hidden: d,
            max_positions: cfg.max_position_embeddings,
        })
    }

    pub fn hidden_size(&self) -> usize {
        self.hidden
    }

    /// The word-embedding matrix (e.g. to check that it stays frozen).
    pub fn word_embedding_weight(&self) -> &Tensor {
        self.word_embeddings.embeddings()
    }

    /// Word embeddings of token ids [B, L] → [B, L, D].
    pub fn embed_ids(&self, ids: &Tensor) -> Result<Tensor> {
        self.word_embeddings.forward(ids)
    }

    /// Forward from input (word) embeddings [B, L, D] and a 0/1 attention mask [B, L] (`None`:
    /// every position is attended, and no mask work is done): adds position and token-type
    /// embeddings, LayerNorm, then the layers. → [B, L, D].
    pub fn forward_embeds(&self, embeds: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let (b, l, _) = embeds.dims3()?;
        if l > self.max_positions {
            candle_core::bail!("sequence of {l} tokens exceeds {}", self.max_positions);
        }
        let dev = embeds.device();
        let positions = Tensor::arange(0u32, l as u32, dev)?;
        let pos = self.position_embeddings.forward(&positions)?.unsqueeze(0)?;
        let types = Tensor::zeros((b, l), DType::U32, dev)?;
        let typ = self.token_type_embeddings.forward(&types)?;
        let x = embeds.broadcast_add(&pos)?.add(&typ)?;
        let mut x = self.embeddings_norm.forward(&x)?;
        let additive = match mask {
            Some(m) => Some(
                ((m.to_dtype(DType::F32)? - 1.0)? * 1e9)?
                    .unsqueeze(1)?
                    .unsqueeze(1)?,
            ),
            None => None,
        };
        for layer in &self.layers {
            x = layer.forward(&x, additive.as_ref())?;
        }
        Ok(x)
    }

    /// Pools an unpadded hidden state [B, L, D] → [B, D] (sentences are never padded here,
    /// so mean pooling is over every position).
    pub fn pool(hidden: &Tensor, pooling: TextPooling) -> Result<Tensor> {
        match pooling {
            TextPooling::Cls => hidden.narrow(1, 0, 1)?.squeeze(1),
            TextPooling::Mean => hidden.mean(1),
        }
    }
}

/// WordPiece tokenizer from a `tokenizer.json`: no padding, truncation to `max_tokens`.
pub struct TextTokenizer {
    inner: tokenizers::Tokenizer,
}

impl TextTokenizer {
    pub fn from_file(path: &Path, max_tokens: usize) -> crate::Result<Self> {
        let err = |m: String| crate::Error::Tokenizer {
            path: path.to_path_buf(),
            message: m,
        };
        let mut inner = tokenizers::Tokenizer::from_file(path).map_err(|e| err(e.to_string()))?;
        inner.with_padding(None);
        inner
            .with_truncation(Some(tokenizers::TruncationParams {
                max_length: max_tokens,
                ..Default::default()
            }))
            .map_err(|e| err(e.to_string()))?;
        Ok(Self { inner })
    }

    /// Token ids of `text` with [CLS] … [SEP].
    pub fn encode(&self, text: &str) -> crate::Result<Vec<u32>> {
        let enc = self
            .inner
            .encode(text, true)
            .map_err(|e| crate::Error::InvalidInput(format!("cannot tokenise {text:?}: {e}")))?;
        Ok(enc.get_ids().to_vec())
    }
}

/// Embeddings of one tokenised text [1, L, D] with `prompt` ([L_p, D], optional) spliced in
/// after [CLS] → [1, L + L_p, D]. Every position is real (no padding): run it without a mask.
pub fn splice_prompt(
    encoder: &TextEncoder,
    ids: &[u32],
    prompt: Option<&Tensor>,
    device: &Device,
) -> Result<Tensor> {
    match prompt {
        None => encoder.embed_ids(&Tensor::new(ids, device)?.unsqueeze(0)?),
        Some(p) => splice_prompts(encoder, ids, &p.unsqueeze(0)?, device),
    }
}

/// Embeddings of one tokenised text with each of K prompts ([K, L_p, D]) spliced in after
/// [CLS] → [K, L + L_p, D]: one batch, so the K sentences take one encoder forward.
pub fn splice_prompts(
    encoder: &TextEncoder,
    ids: &[u32],
    prompts: &Tensor,
    device: &Device,
) -> Result<Tensor> {
    let k = prompts.dim(0)?;
    let emb = encoder.embed_ids(&Tensor::new(ids, device)?.unsqueeze(0)?)?;
    let (_, l, d) = emb.dims3()?;
    let head = emb.narrow(1, 0, 1)?.broadcast_as((k, 1, d))?;
    let tail = emb.narrow(1, 1, l - 1)?.broadcast_as((k, l - 1, d))?;
    Tensor::cat(&[&head, prompts, &tail], 1)
}
