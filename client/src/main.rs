//! `a2r-client`: command line for the adapt2reward service — `health`, `info`, `score`.
use std::path::PathBuf;
use std::time::Duration;

use a2r_client::{RewardClient, Video};
use clap::{Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(name = "a2r-client", version, about = "adapt2reward gRPC client")]
struct Cli {
    /// Server address (host:port or http://host:port).
    #[arg(
        long,
        env = "A2R_SERVER",
        default_value = "127.0.0.1:50051",
        global = true
    )]
    addr: String,
    /// Tries of `info` and `score` while the server is unreachable (restarting), with
    /// backoff; 1 turns retries off. `health` always answers at once (see --wait).
    #[arg(long, env = "A2R_RETRIES", default_value_t = 5, global = true)]
    retries: u32,
    /// Bearer token for a server with access control.
    #[arg(long, env = "A2R_TOKEN", hide_env_values = true, global = true)]
    token: Option<String>,
    /// TLS: the CA certificate (PEM) that signed the server's certificate; connects over TLS.
    #[arg(long, env = "A2R_TLS_CA", global = true)]
    tls_ca: Option<std::path::PathBuf>,
    /// TLS: the name the server's certificate is for [default: the host of --addr].
    #[arg(long, env = "A2R_TLS_DOMAIN", global = true)]
    tls_domain: Option<String>,
    /// Mutual TLS: this client's certificate and key (PEM).
    #[arg(
        long,
        env = "A2R_TLS_CLIENT_CERT",
        global = true,
        requires = "tls_client_key"
    )]
    tls_client_cert: Option<std::path::PathBuf>,
    #[arg(
        long,
        env = "A2R_TLS_CLIENT_KEY",
        global = true,
        requires = "tls_client_cert"
    )]
    tls_client_key: Option<std::path::PathBuf>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Output {
    Table,
    Json,
}

#[derive(Subcommand)]
enum Cmd {
    /// Print the server's health (exit code 0 only when SERVING).
    Health {
        /// Wait up to this many seconds for SERVING.
        #[arg(long, default_value_t = 0)]
        wait: u64,
    },
    /// Print the model's info and the server's limits (JSON).
    Info,
    /// Score videos (folders of PNG/JPEG frames in name order, or .npy uint8 (T, H, W, 3)).
    Score {
        #[arg(long)]
        instruction: String,
        #[arg(long, value_enum, default_value_t = Output::Table)]
        output: Output,
        /// Send every frame and let the server sample (default: sample client-side).
        #[arg(long)]
        all_frames: bool,
        #[arg(required = true)]
        videos: Vec<PathBuf>,
    },
}

fn info_json(i: &a2r_client::proto::ModelInfo) -> serde_json::Value {
    let l = i.limits.unwrap_or_default();
    serde_json::json!({
        "model_id": i.model_id,
        "content_hash": i.content_hash,
        "adapter_trained": i.adapter_trained,
        "frames_per_trajectory": i.frames_per_trajectory,
        "sampling": i.sampling().as_str_name(),
        "reward": i.reward().as_str_name(),
        "views": i.views,
        "image_width": i.image_width,
        "image_height": i.image_height,
        "failure_prompt_instructions": i.failure_prompt_instructions,
        "failure_prompts_per_instruction": i.failure_prompts_per_instruction,
        "frame_encoder": i.frame_encoder,
        "text_encoder": i.text_encoder,
        "limits": {
            "max_message_bytes": l.max_message_bytes,
            "max_trajectories_per_request": l.max_trajectories_per_request,
            "max_frames_per_trajectory": l.max_frames_per_trajectory,
            "max_frames_per_request": l.max_frames_per_request,
            "max_frame_pixels": l.max_frame_pixels,
            "max_frame_side": l.max_frame_side,
        }
    })
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let mut client = match &cli.tls_ca {
        Some(ca) => {
            let read = |p: &std::path::Path| {
                std::fs::read(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))
            };
            let identity = match (&cli.tls_client_cert, &cli.tls_client_key) {
                (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
                _ => None,
            };
            RewardClient::connect_lazy_tls(
                &cli.addr,
                &read(ca)?,
                cli.tls_domain.as_deref(),
                identity.as_ref().map(|(c, k)| (c.as_slice(), k.as_slice())),
            )?
        }
        None => RewardClient::connect_lazy(&cli.addr)?,
    };
    if let Some(t) = &cli.token {
        client = client.with_token(t)?;
    }
    client.retry.attempts = cli.retries.max(1);
    match cli.cmd {
        Cmd::Health { wait } => {
            client.retry = a2r_client::RetryPolicy::none();
            if wait > 0 {
                let _ = client.wait_for_health(Duration::from_secs(wait)).await;
            }
            let status = client.health().await?;
            println!("{}", status.as_str_name());
            if status != tonic_health::pb::health_check_response::ServingStatus::Serving {
                std::process::exit(1);
            }
        }
        Cmd::Info => {
            let i = client.info().await?;
            println!("{}", serde_json::to_string_pretty(&info_json(&i))?);
        }
        Cmd::Score {
            instruction,
            output,
            all_frames,
            videos,
        } => {
            client.sample_client_side = !all_frames;
            let loaded = videos
                .iter()
                .map(|p| Video::load(p))
                .collect::<Result<Vec<_>, _>>()?;
            let batch = client.score_batch(&instruction, &loaded).await?;
            match output {
                Output::Json => {
                    let rows: Vec<_> = videos
                        .iter()
                        .zip(&batch.scores)
                        .map(|(p, s)| {
                            serde_json::json!({
                                "video": p.display().to_string(),
                                "reward": s.reward,
                                "similarity": s.similarity,
                                "success_probability": s.success_probability,
                                "failure_similarities": s.failure_similarities,
                            })
                        })
                        .collect();
                    let doc = serde_json::json!({
                        "instruction": instruction,
                        "model_id": batch.model_id,
                        "requests": batch.requests,
                        "queue_time_us": batch.queue_time_us,
                        "compute_time_us": batch.compute_time_us,
                        "scores": rows,
                    });
                    println!("{}", serde_json::to_string_pretty(&doc)?);
                }
                Output::Table => {
                    println!("instruction: {instruction}   model: {}", batch.model_id);
                    println!(
                        "{:<40} {:>9} {:>10} {:>10}  failure similarities",
                        "video", "reward", "similarity", "p(success)"
                    );
                    for (p, s) in videos.iter().zip(&batch.scores) {
                        let prob = s
                            .success_probability
                            .map(|v| format!("{v:.4}"))
                            .unwrap_or_else(|| "-".into());
                        let fails: Vec<String> = s
                            .failure_similarities
                            .iter()
                            .map(|v| format!("{v:.4}"))
                            .collect();
                        println!(
                            "{:<40} {:>9.4} {:>10.4} {:>10}  {}",
                            p.display().to_string(),
                            s.reward,
                            s.similarity,
                            prob,
                            fails.join(" ")
                        );
                    }
                    println!(
                        "{} request(s), queue {} us, compute {} us",
                        batch.requests, batch.queue_time_us, batch.compute_time_us
                    );
                }
            }
        }
    }
    Ok(())
}
