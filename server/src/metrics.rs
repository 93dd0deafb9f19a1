//! Prometheus metrics of the server (the `prometheus-client` crate writes the exposition
//! format), served at `/metrics` on their own port (`--metrics-addr`, `off` to disable):
//! requests by RPC and status code, trajectories and sampled frames scored, queue and compute
//! time, batch sizes, requests in flight and jobs queued, text-cache hits and misses, the memory
//! budget's use, and the model's identity as an info metric.
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::metrics::info::Info;
use prometheus_client::registry::{Metric, Registry};
use tokio::net::TcpListener;

type Labels = Vec<(String, String)>;

/// Registers `metric` under `name` and returns it (clones share one value).
fn add<M: Metric + Clone>(r: &mut Registry, name: &str, help: &str, metric: M) -> M {
    r.register(name, help, metric.clone());
    metric
}

/// Every metric of the server; cheap to clone (shared counters).
#[derive(Clone)]
pub struct Metrics {
    registry: Arc<Mutex<Registry>>,
    requests: Family<Labels, Counter>,
    pub trajectories: Counter,
    pub frames: Counter,
    /// Pieces requests were scored in (one per request unless pipelined).
    pub pieces: Counter,
    pub queue_seconds: Histogram,
    pub compute_seconds: Histogram,
    pub batch_requests: Histogram,
    pub batch_frames: Histogram,
    pub in_flight: Gauge,
    pub queued_jobs: Gauge,
    pub text_cache_hits: Counter,
    pub text_cache_misses: Counter,
    pub budget_bytes: Gauge,
    pub budget_in_use: Gauge,
    pub budget_peak: Gauge,
    pub budget_rejections: Counter,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Self {
        let mut r = Registry::with_prefix("a2r");
        let seconds = || Histogram::new(exponential_buckets(0.001, 2.0, 16));
        // Fields are initialised in the order written: the registry is moved in last.
        Self {
            requests: add(
                &mut r,
                "requests",
                "Calls answered, by RPC and gRPC status code (a stream counts each message)",
                Family::default(),
            ),
            trajectories: add(
                &mut r,
                "trajectories_scored",
                "Trajectories scored",
                Counter::default(),
            ),
            frames: add(
                &mut r,
                "frames_scored",
                "Sampled frames scored (T per trajectory), before deduplication",
                Counter::default(),
            ),
            pieces: add(
                &mut r,
                "pipeline_pieces",
                "Pieces requests were preprocessed and scored in (--pipeline-frames)",
                Counter::default(),
            ),
            queue_seconds: add(
                &mut r,
                "queue_seconds",
                "Time a call's job waited for an inference worker",
                seconds(),
            ),
            compute_seconds: add(
                &mut r,
                "compute_seconds",
                "Time of a call's preprocessing and its batch's inference",
                seconds(),
            ),
            batch_requests: add(
                &mut r,
                "batch_requests",
                "Requests scored together in one frame-encoder batch",
                Histogram::new(exponential_buckets(1.0, 2.0, 8)),
            ),
            batch_frames: add(
                &mut r,
                "batch_frames",
                "Sampled frames in one frame-encoder batch",
                Histogram::new(exponential_buckets(4.0, 2.0, 12)),
            ),
            in_flight: add(
                &mut r,
                "in_flight_requests",
                "Admitted calls not yet answered",
                Gauge::default(),
            ),
            queued_jobs: add(
                &mut r,
                "queued_jobs",
                "Jobs waiting for an inference worker",
                Gauge::default(),
            ),
            text_cache_hits: add(
                &mut r,
                "text_cache_hits",
                "Instructions whose text features came from the cache",
                Counter::default(),
            ),
            text_cache_misses: add(
                &mut r,
                "text_cache_misses",
                "Instructions whose text features had to be computed",
                Counter::default(),
            ),
            budget_bytes: add(
                &mut r,
                "memory_budget_bytes",
                "The memory budget for reward calls (--memory-budget-bytes)",
                Gauge::default(),
            ),
            budget_in_use: add(
                &mut r,
                "memory_in_use_bytes",
                "Budget held now by calls being received, queued and scored",
                Gauge::default(),
            ),
            budget_peak: add(
                &mut r,
                "memory_in_use_peak_bytes",
                "The most budget held at once since start-up",
                Gauge::default(),
            ),
            budget_rejections: add(
                &mut r,
                "memory_budget_rejections",
                "Calls or message frames refused because the budget was full",
                Counter::default(),
            ),
            registry: Arc::new(Mutex::new(r)),
        }
    }

    /// Counts one answered call of `rpc` with `code`.
    pub fn request(&self, rpc: &str, code: tonic::Code) {
        self.requests
            .get_or_create(&vec![
                ("rpc".to_string(), rpc.to_string()),
                ("code".to_string(), format!("{code:?}")),
            ])
            .inc();
    }

    /// Records a scored call: its trajectories, sampled frames, queue and compute time.
    pub fn scored(&self, trajectories: usize, frames: usize, queue: Duration, compute: Duration) {
        self.trajectories.inc_by(trajectories as u64);
        self.frames.inc_by(frames as u64);
        self.queue_seconds.observe(queue.as_secs_f64());
        self.compute_seconds.observe(compute.as_secs_f64());
    }

    /// Records the loaded model's identity (`a2r_model_info`).
    pub fn model(&self, model_id: &str, content_hash: &str, precision: &str) {
        let info = Info::new(vec![
            ("model_id".to_string(), model_id.to_string()),
            ("content_hash".to_string(), content_hash.to_string()),
            ("precision".to_string(), precision.to_string()),
        ]);
        if let Ok(mut r) = self.registry.lock() {
            r.register("model", "The model being served", info);
        }
    }

    /// The exposition text.
    pub fn render(&self) -> String {
        let mut out = String::new();
        if let Ok(r) = self.registry.lock() {
            if let Err(e) = encode(&mut out, &r) {
                tracing::warn!("cannot encode metrics: {e}");
            }
        }
        out
    }
}

/// Serves `GET /metrics` on `listener` until the process ends.
pub async fn serve(listener: TcpListener, metrics: Metrics) {
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let m = metrics.clone();
            async move {
                (
                    [(
                        http::header::CONTENT_TYPE,
                        "application/openmetrics-text; version=1.0.0; charset=utf-8",
                    )],
                    m.render(),
                )
            }
        }),
    );
    if let Err(e) = axum::serve(listener, app).await {
        tracing::warn!("metrics endpoint stopped: {e}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_appear_in_the_exposition() {
        let m = Metrics::new();
        m.request("ScoreTrajectories", tonic::Code::Ok);
        m.request("ScoreTrajectories", tonic::Code::Ok);
        m.request("ScoreTrajectories", tonic::Code::InvalidArgument);
        m.scored(3, 12, Duration::from_millis(2), Duration::from_millis(30));
        m.model("m1", "abc", "f32");
        let text = m.render();
        assert!(
            text.contains(r#"a2r_requests_total{rpc="ScoreTrajectories",code="Ok"} 2"#),
            "{text}"
        );
        assert!(text.contains(r#"code="InvalidArgument"} 1"#), "{text}");
        assert!(text.contains("a2r_trajectories_scored_total 3"), "{text}");
        assert!(text.contains("a2r_frames_scored_total 12"), "{text}");
        assert!(text.contains("a2r_compute_seconds_count 1"), "{text}");
        assert!(
            text.contains(r#"a2r_model_info{model_id="m1",content_hash="abc",precision="f32"} 1"#),
            "{text}"
        );
    }
}
