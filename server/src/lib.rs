//! The adapt2reward gRPC server as a library: [`run`] serves the reward service, health and
//! reflection on a listener until a shutdown future completes, so the `a2r-server` binary and
//! in-process tests start exactly the same server. It listens at once with health
//! NOT_SERVING, loads and warms the model on inference threads, then reports SERVING; when
//! `shutdown` completes it reports NOT_SERVING, drains in-flight calls and returns.
mod auth;
mod budget;
pub mod config;
mod decode_errors;
mod info;
pub mod metrics;
mod service;
mod status;
pub mod validate;
mod worker;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use adapt2reward::input::InputBuilder;
use adapt2reward::paths;
use adapt2reward::preprocess::FrameLimits;
use adapt2reward_proto::v1::reward_service_server::RewardServiceServer;
use tokio::net::TcpListener;
use tokio::sync::{OnceCell, Semaphore};
use tonic::codec::CompressionEncoding;
use tonic_health::ServingStatus;

pub use config::{LogFormat, ServerArgs};
use service::{Ready, RewardSvc, State};
use validate::RequestLimits;
use worker::{InferencePool, PoolSettings};

/// Why the server could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The model could not be loaded or warmed (names the file and the key where it can).
    #[error("start-up failed: {0}")]
    StartUp(String),
    #[error("cannot serve: {0}")]
    Transport(String),
}

/// The TLS settings of `args` (None: plain HTTP/2), reading the PEM files.
fn tls_config(args: &ServerArgs) -> Result<Option<tonic::transport::ServerTlsConfig>, ServeError> {
    use tonic::transport::{Certificate, Identity, ServerTlsConfig};
    let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) else {
        return Ok(None);
    };
    let read = |p: &std::path::Path| {
        std::fs::read(p).map_err(|e| ServeError::StartUp(format!("TLS file {}: {e}", p.display())))
    };
    let mut tls = ServerTlsConfig::new().identity(Identity::from_pem(read(cert)?, read(key)?));
    if let Some(ca) = &args.tls_client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read(ca)?));
    }
    tracing::info!(
        mutual = args.tls_client_ca.is_some(),
        "TLS with the certificate {}",
        cert.display()
    );
    Ok(Some(tls))
}

/// Sets the health of the whole server ("") and of the reward service together.
async fn set_health(reporter: &tonic_health::server::HealthReporter, status: ServingStatus) {
    reporter.set_service_status("", status).await;
    reporter
        .set_service_status(
            <RewardServiceServer<RewardSvc> as tonic::server::NamedService>::NAME,
            status,
        )
        .await;
}

/// Serves on `listener` with `args` until `shutdown` completes, then drains in-flight calls
/// (at most `args.shutdown_grace_seconds`). A shutdown while the model is still loading
/// returns at once. The metrics endpoint listens at `args.metrics_addr` (unless `off`).
pub async fn run<F>(listener: TcpListener, shutdown: F, args: ServerArgs) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let metrics = match args.metrics_addr.0 {
        Some(addr) => Some(
            TcpListener::bind(addr)
                .await
                .map_err(|e| ServeError::Transport(format!("metrics address {addr}: {e}")))?,
        ),
        None => None,
    };
    run_with_metrics(listener, metrics, shutdown, args).await
}

/// As [`run`], with the metrics endpoint on `metrics` (already bound; `None`: no endpoint).
pub async fn run_with_metrics<F>(
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    shutdown: F,
    args: ServerArgs,
) -> Result<(), ServeError>
where
    F: Future<Output = ()> + Send,
{
    let metrics = metrics::Metrics::new();
    let budget = budget::Budget::new(args.memory_budget_bytes, metrics.clone());
    if let Some(l) = metrics_listener {
        let addr = l
            .local_addr()
            .map_err(|e| ServeError::Transport(e.to_string()))?;
        tracing::info!(%addr, "metrics at http://{addr}/metrics");
        tokio::spawn(metrics::serve(l, metrics.clone()));
    }
    let model_dir = args
        .model_dir
        .clone()
        .unwrap_or_else(paths::default_model_dir);
    let search = vec![args.backbones.clone().unwrap_or_else(paths::backbones_dir)];
    let transport = |e: &dyn std::fmt::Display| ServeError::Transport(e.to_string());

    let tokens = auth::Tokens::load(
        args.auth_tokens_file.as_deref(),
        args.auth_tokens.as_deref(),
    )
    .map_err(|e| ServeError::StartUp(e.to_string()))?;
    if tokens.enabled() {
        tracing::info!(
            protect_health = args.auth_protect_health,
            "reward RPCs require a bearer token"
        );
    }
    // Health and reflection get the same check only when asked to (probes cannot send tokens).
    let open_tokens = if args.auth_protect_health {
        tokens.clone()
    } else {
        auth::Tokens::default()
    };
    let guard = move |t: auth::Tokens| move |req| t.check(req);
    let (reporter, health) = tonic_health::server::health_reporter();
    set_health(&reporter, ServingStatus::NotServing).await;
    let reflection_v1 = info::reflection_builder()
        .build_v1()
        .map_err(|e| transport(&e))?;
    let reflection_v1alpha = info::reflection_builder()
        .build_v1alpha()
        .map_err(|e| transport(&e))?;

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
        pipeline_frames: args.pipeline_frames,
        metrics: metrics.clone(),
        budget: budget.clone(),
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

    let local = listener.local_addr().map_err(|e| transport(&e))?;
    tracing::info!(addr = %local, model_dir = %model_dir.display(), "listening; loading model");

    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    use tonic::service::interceptor::InterceptedService;
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls_config(&args)? {
        builder = builder
            .tls_config(tls)
            .map_err(|e| ServeError::StartUp(format!("TLS: {e}")))?;
    }
    let server = builder
        .layer(decode_errors::layer())
        .layer(budget::layer(budget.clone()))
        .add_service(InterceptedService::new(health, guard(open_tokens.clone())))
        .add_service(InterceptedService::new(
            reflection_v1,
            guard(open_tokens.clone()),
        ))
        .add_service(InterceptedService::new(
            reflection_v1alpha,
            guard(open_tokens),
        ))
        .add_service(InterceptedService::new(svc, guard(tokens)))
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
    let pool_metrics = metrics.clone();
    let load = tokio::task::spawn_blocking(move || {
        InferencePool::start(dir, search, settings, pool_metrics)
    });
    tokio::pin!(shutdown);
    tokio::select! {
        loaded = load => match loaded {
            Ok(Ok((pool, loaded))) => {
                if !loaded.manifest.adapter_trained {
                    tracing::warn!(
                        model_id = %loaded.manifest.model_id,
                        "the adapter of this model is UNTRAINED (seeded initialisation): \
                         rewards are not meaningful until a trained adapter is loaded"
                    );
                }
                metrics.model(
                    &loaded.manifest.model_id,
                    &loaded.content_hash,
                    &loaded.precision.to_string(),
                );
                let ready = Ready {
                    input: InputBuilder::new(&loaded.manifest.config),
                    info: info::model_info(&loaded, &args),
                    pool,
                };
                let _ = state.ready.set(ready);
                set_health(&reporter, ServingStatus::Serving).await;
                tracing::info!(addr = %local, "SERVING");
            }
            Ok(Err(e)) => {
                tracing::error!("start-up failed: {e}");
                return Err(ServeError::StartUp(e));
            }
            Err(e) => {
                tracing::error!("start-up failed: model loader panicked: {e}");
                return Err(ServeError::StartUp(format!("model loader panicked: {e}")));
            }
        },
        _ = &mut shutdown => {
            tracing::info!("shutdown requested while loading; exiting");
            return Ok(());
        }
        res = &mut server => {
            return Err(ServeError::Transport(format!("server stopped unexpectedly: {res:?}")));
        }
    }

    tokio::select! {
        _ = &mut shutdown => {}
        res = &mut server => {
            return Err(ServeError::Transport(format!("server stopped unexpectedly: {res:?}")));
        }
    }
    tracing::info!("shutdown requested: NOT_SERVING, draining in-flight calls");
    set_health(&reporter, ServingStatus::NotServing).await;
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
