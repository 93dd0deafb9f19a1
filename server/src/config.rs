//! Server settings: command-line flags with environment-variable fallbacks.
use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Parser, ValueEnum};

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// Where the metrics endpoint listens: an address, or nowhere (`off`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MetricsAddr(pub Option<SocketAddr>);

fn parse_metrics_addr(s: &str) -> Result<MetricsAddr, String> {
    if s.eq_ignore_ascii_case("off") {
        return Ok(MetricsAddr(None));
    }
    s.parse()
        .map(|a| MetricsAddr(Some(a)))
        .map_err(|e| format!("{s:?} is not host:port or `off`: {e}"))
}

/// adapt2reward gRPC server.
#[derive(Debug, Clone, Parser)]
#[command(name = "a2r-server", version, about)]
pub struct ServerArgs {
    /// Address to listen on (port 0 picks a free port; see --bound-addr-file).
    #[arg(long, env = "A2R_ADDR", default_value = "0.0.0.0:50051")]
    pub addr: SocketAddr,
    /// Model directory [default: $A2R_HOME/models/default].
    #[arg(long, env = "A2R_MODEL_DIR")]
    pub model_dir: Option<PathBuf>,
    /// Directory searched for backbone files a model does not hold [default: $A2R_HOME/backbones].
    #[arg(long, env = "A2R_BACKBONES")]
    pub backbones: Option<PathBuf>,
    /// Write the bound address (host:port) to this file once listening.
    #[arg(long, env = "A2R_BOUND_ADDR_FILE")]
    pub bound_addr_file: Option<PathBuf>,
    /// Largest gRPC message accepted and sent, in bytes.
    #[arg(long, env = "A2R_MAX_MESSAGE_BYTES", default_value_t = 256 * 1024 * 1024)]
    pub max_message_bytes: usize,
    /// Most trajectories in one request.
    #[arg(long, env = "A2R_MAX_TRAJECTORIES", default_value_t = 1024)]
    pub max_trajectories: u32,
    /// Most frames in one trajectory.
    #[arg(long, env = "A2R_MAX_FRAMES_PER_TRAJECTORY", default_value_t = 4096)]
    pub max_frames_per_trajectory: u32,
    /// Most frames across all trajectories of one request.
    #[arg(long, env = "A2R_MAX_FRAMES_PER_REQUEST", default_value_t = 65536)]
    pub max_frames_per_request: u32,
    /// Largest frame, in pixels (at most 67108864, what the decoder will allocate for).
    #[arg(long, env = "A2R_MAX_FRAME_PIXELS", default_value_t = 4096 * 4096,
          value_parser = clap::value_parser!(u64).range(1..=adapt2reward::preprocess::DECODE_LIMITS.max_pixels))]
    pub max_frame_pixels: u64,
    /// Largest frame side, in pixels (at most 16384).
    #[arg(long, env = "A2R_MAX_FRAME_SIDE", default_value_t = 8192,
          value_parser = clap::value_parser!(u32).range(1..=adapt2reward::preprocess::DECODE_LIMITS.max_side as i64))]
    pub max_frame_side: u32,
    /// Requests admitted at once; more fail at once with RESOURCE_EXHAUSTED.
    #[arg(long, env = "A2R_MAX_CONCURRENT_REQUESTS", default_value_t = 64)]
    pub max_concurrent_requests: usize,
    /// Bytes the server may hold for reward calls: messages being received, then each admitted
    /// call's decoded request and model input until it answers; a call past it gets
    /// RESOURCE_EXHAUSTED.
    #[arg(long, env = "A2R_MEMORY_BUDGET_BYTES", default_value_t = 1 << 30)]
    pub memory_budget_bytes: u64,
    /// Inference threads, each with its own copy of the model.
    #[arg(long, env = "A2R_INFERENCE_THREADS", default_value_t = 1)]
    pub inference_threads: usize,
    /// Frame-encoder arithmetic: `bf16` (oneDNN on AMX-BF16/AVX512-BF16, falling back to f32
    /// with a warning where the CPU or libdnnl2 lacks it), `int8` (oneDNN's int8 matmuls, u8
    /// rows times 7-bit weights; f32 where libdnnl2 is missing) or `f32`.
    #[arg(long, env = "A2R_PRECISION", default_value = "bf16")]
    pub precision: adapt2reward::config::Precision,
    /// Frames per frame-encoder chunk [default: the model's max_batch_frames].
    #[arg(long, env = "A2R_FRAME_CHUNK")]
    pub frame_chunk: Option<usize>,
    /// Dynamic batching: the most sampled frames one frame-encoder batch gathers from queued
    /// requests (a larger request still runs, alone).
    #[arg(long, env = "A2R_BATCH_MAX_FRAMES", default_value_t = 1024)]
    pub batch_max_frames: usize,
    /// Dynamic batching: how long a batch waits for more requests after its first, in
    /// milliseconds (0: only what is already queued).
    #[arg(long, env = "A2R_BATCH_MAX_WAIT_MS", default_value_t = 2)]
    pub batch_max_wait_ms: u64,
    /// Pipelining: a request of more sampled frames is preprocessed and scored in pieces of
    /// this many, the next piece decoded while the previous one is scored (0, the default: the
    /// whole request first). Identical frames are encoded once within a piece (or batch). On
    /// a 2-core machine it measured no gain (both stages share the cores; docs/serving.md);
    /// it pays where the frame encoder leaves cores free.
    #[arg(long, env = "A2R_PIPELINE_FRAMES", default_value_t = 0)]
    pub pipeline_frames: usize,
    /// Instructions whose text features are kept (LRU).
    #[arg(long, env = "A2R_TEXT_CACHE_ENTRIES", default_value_t = 256)]
    pub text_cache_entries: usize,
    /// Longest a drain on SIGTERM/SIGINT waits for in-flight calls, in seconds.
    #[arg(long, env = "A2R_SHUTDOWN_GRACE_SECONDS", default_value_t = 30)]
    pub shutdown_grace_seconds: u64,
    /// Address of the Prometheus `/metrics` endpoint (HTTP), or `off`.
    #[arg(long, env = "A2R_METRICS_ADDR", default_value = "0.0.0.0:9464", value_parser = parse_metrics_addr)]
    pub metrics_addr: MetricsAddr,
    /// Bearer tokens accepted for the reward RPCs, one per line (blank lines and `#` comments
    /// skipped); without tokens (this and --auth-tokens unset) the server is open.
    #[arg(long, env = "A2R_AUTH_TOKENS_FILE")]
    pub auth_tokens_file: Option<PathBuf>,
    /// Bearer tokens, comma-separated (prefer the environment variable or the file: a command
    /// line is visible to other users of the machine).
    #[arg(long, env = "A2R_AUTH_TOKENS", hide_env_values = true)]
    pub auth_tokens: Option<String>,
    /// Require a token for health and reflection too (default: they stay open for probes).
    #[arg(long, env = "A2R_AUTH_PROTECT_HEALTH")]
    pub auth_protect_health: bool,
    /// TLS: the server's certificate chain (PEM); with --tls-key, the server speaks only TLS.
    #[arg(long, env = "A2R_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// TLS: the server's private key (PEM).
    #[arg(long, env = "A2R_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: only clients with a certificate signed by this CA (PEM) may connect.
    #[arg(long, env = "A2R_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// Log format.
    #[arg(long, env = "A2R_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_limits_cannot_exceed_what_the_decoder_allocates_for() {
        let parse = |flag: &str, v: &str| ServerArgs::try_parse_from(["a2r-server", flag, v]);
        let max = adapt2reward::preprocess::DECODE_LIMITS;
        assert!(parse("--max-frame-pixels", &max.max_pixels.to_string()).is_ok());
        let e = parse("--max-frame-pixels", &(max.max_pixels + 1).to_string()).unwrap_err();
        assert!(e.to_string().contains("max-frame-pixels"), "{e}");
        assert!(parse("--max-frame-side", &(max.max_side + 1).to_string()).is_err());
        assert!(parse("--max-frame-side", "0").is_err());
    }
}
