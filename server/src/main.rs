//! `a2r-server`: the adapt2reward gRPC server. Listens at once with health NOT_SERVING, loads
//! and warms the model on inference threads, then reports SERVING; on SIGTERM/SIGINT it reports
//! NOT_SERVING, drains in-flight calls and exits.
mod config;
mod service;
mod validate;
mod worker;

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use adapt2reward::paths;
use adapt2reward::preprocess::{FrameLimits, Preprocessor};
use adapt2reward::sampling::SamplingRule;
use adapt2reward_proto::v1::reward_service_server::RewardServiceServer;
use adapt2reward_proto::v1::{FrameSampling, ModelInfo, ServerLimits};
use clap::Parser;
use tokio::sync::{OnceCell, Semaphore};
use tonic::codec::CompressionEncoding;
use tonic_health::ServingStatus;

use config::{LogFormat, ServerArgs};
use service::{Ready, RewardSvc, State};
use validate::RequestLimits;
use worker::{InferencePool, LoadedInfo, PoolSettings};

fn init_tracing(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| "info,h2=warn,hyper=warn,tower=warn".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().flatten_event(true).init(),
    }
}

fn write_bound_addr(path: &Path, addr: &std::net::SocketAddr) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, addr.to_string())?;
    std::fs::rename(&tmp, path)
}

/// The proto value of the model's frame-sampling rule.
fn frame_sampling(rule: SamplingRule) -> FrameSampling {
    match rule {
        SamplingRule::SegmentMiddle => FrameSampling::SegmentMiddle,
        SamplingRule::SegmentEnd => FrameSampling::SegmentEnd,
        SamplingRule::SegmentMiddleWithLast => FrameSampling::SegmentMiddleWithLast,
    }
}

fn model_info(loaded: &LoadedInfo, args: &ServerArgs) -> ModelInfo {
    let m = &loaded.manifest;
    let c = &m.config;
    ModelInfo {
        model_id: m.model_id.clone(),
        content_hash: loaded.content_hash.clone(),
        adapter_trained: m.adapter_trained,
        frames_per_trajectory: c.frames as u32,
        sampling: frame_sampling(c.sampling) as i32,
        image_width: c.image_width as u32,
        image_height: c.image_height as u32,
        failure_prompt_instructions: m.failure_prompt_tasks.clone(),
        failure_prompts_per_instruction: if m.failure_prompt_tasks.is_empty() {
            0
        } else {
            c.prompts_per_task as u32
        },
        limits: Some(ServerLimits {
            max_message_bytes: args.max_message_bytes as u64,
            max_trajectories_per_request: args.max_trajectories,
            max_frames_per_trajectory: args.max_frames_per_trajectory,
            max_frames_per_request: args.max_frames_per_request,
            max_frame_pixels: args.max_frame_pixels,
            max_frame_side: args.max_frame_side,
        }),
        frame_encoder: c.frame_encoder_name.clone(),
        text_encoder: c.text_encoder_name.clone(),
        precision: loaded.precision.to_string(),
    }
}

/// Reflection over the reward service, health, and both reflection versions, so that
/// `grpcurl list` shows the same services whichever version it speaks.
fn reflection_builder() -> tonic_reflection::server::Builder<'static> {
    tonic_reflection::server::Builder::configure()
        .include_reflection_service(false)
        .register_encoded_file_descriptor_set(adapt2reward_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET)
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = ctrl_c => {},
                    _ = term.recv() => {},
                }
            }
            Err(_) => {
                let _ = ctrl_c.await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = ServerArgs::parse();
    init_tracing(args.log_format);
    let model_dir = args
        .model_dir
        .clone()
        .unwrap_or_else(paths::default_model_dir);
    let search = vec![args.backbones.clone().unwrap_or_else(paths::backbones_dir)];

    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_service_status("", ServingStatus::NotServing)
        .await;
    reporter
        .set_not_serving::<RewardServiceServer<RewardSvc>>()
        .await;
    let reflection_v1 = reflection_builder().build_v1()?;
    let reflection_v1alpha = reflection_builder().build_v1alpha()?;

    let state = Arc::new(State {
        ready: OnceCell::new(),
        limits: RequestLimits {
            max_trajectories: args.max_trajectories,
            max_frames_per_trajectory: args.max_frames_per_trajectory,
            max_frames_per_request: args.max_frames_per_request,
            frame: FrameLimits {
                max_pixels: args.max_frame_pixels,
                max_side: args.max_frame_side,
            },
        },
        admission: Arc::new(Semaphore::new(args.max_concurrent_requests.max(1))),
        max_concurrent: args.max_concurrent_requests.max(1),
    });
    let svc = RewardServiceServer::new(RewardSvc {
        state: state.clone(),
    })
    .max_decoding_message_size(args.max_message_bytes)
    .max_encoding_message_size(args.max_message_bytes)
    .accept_compressed(CompressionEncoding::Gzip)
    .accept_compressed(CompressionEncoding::Zstd)
    .send_compressed(CompressionEncoding::Gzip)
    .send_compressed(CompressionEncoding::Zstd);

    let listener = tokio::net::TcpListener::bind(args.addr).await?;
    let local = listener.local_addr()?;
    if let Some(p) = &args.bound_addr_file {
        write_bound_addr(p, &local)?;
    }
    tracing::info!(addr = %local, model_dir = %model_dir.display(), "listening; loading model");

    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tonic::transport::Server::builder()
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(svc)
        .serve_with_incoming_shutdown(
            tokio_stream::wrappers::TcpListenerStream::new(listener),
            async {
                let _ = stop_rx.await;
            },
        );
    let mut server = tokio::spawn(server);

    let settings = PoolSettings {
        threads: args.inference_threads,
        precision: args.precision,
        frame_chunk: args.frame_chunk,
        batch_max_frames: args.batch_max_frames,
        batch_max_wait: Duration::from_millis(args.batch_max_wait_ms),
        text_cache_entries: args.text_cache_entries,
    };
    let dir = model_dir.clone();
    let load = tokio::task::spawn_blocking(move || InferencePool::start(dir, search, settings));
    let signal = shutdown_signal();
    tokio::pin!(signal);
    tokio::select! {
        loaded = load => match loaded {
            Ok(Ok((pool, info))) => {
                if !info.manifest.adapter_trained {
                    tracing::warn!(
                        model_id = %info.manifest.model_id,
                        "the adapter of this model is UNTRAINED (seeded initialisation): \
                         rewards are not meaningful until a trained adapter is loaded"
                    );
                }
                let cfg = &info.manifest.config;
                let ready = Ready {
                    preprocessor: Preprocessor::new(cfg.image_width, cfg.image_height),
                    frames: cfg.frames,
                    sampling: cfg.sampling,
                    info: model_info(&info, &args),
                    pool,
                };
                let _ = state.ready.set(ready);
                reporter.set_service_status("", ServingStatus::Serving).await;
                reporter.set_serving::<RewardServiceServer<RewardSvc>>().await;
                tracing::info!(addr = %local, "SERVING");
            }
            Ok(Err(e)) => {
                tracing::error!("start-up failed: {e}");
                eprintln!("a2r-server: start-up failed: {e}");
                std::process::exit(1);
            }
            Err(e) => {
                tracing::error!("start-up failed: model loader panicked: {e}");
                std::process::exit(1);
            }
        },
        _ = &mut signal => {
            tracing::info!("signal received while loading; exiting");
            return Ok(());
        }
        res = &mut server => {
            anyhow::bail!("server stopped unexpectedly: {res:?}");
        }
    }

    tokio::select! {
        _ = &mut signal => {}
        res = &mut server => {
            anyhow::bail!("server stopped unexpectedly: {res:?}");
        }
    }
    tracing::info!("shutdown requested: NOT_SERVING, draining in-flight calls");
    reporter
        .set_service_status("", ServingStatus::NotServing)
        .await;
    reporter
        .set_not_serving::<RewardServiceServer<RewardSvc>>()
        .await;
    let _ = stop_tx.send(());
    let grace = Duration::from_secs(args.shutdown_grace_seconds);
    match tokio::time::timeout(grace, server).await {
        Ok(Ok(Ok(()))) => tracing::info!("drained; bye"),
        Ok(Ok(Err(e))) => tracing::warn!("server ended with an error: {e}"),
        Ok(Err(e)) => tracing::warn!("server task failed: {e}"),
        Err(_) => tracing::warn!("drain did not finish within {grace:?}; exiting"),
    }
    Ok(())
}
