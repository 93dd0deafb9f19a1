//! Inference off the async runtime: worker threads, each owning a copy of the model, fed by a
//! queue of jobs. A worker takes the first queued job, gathers more (any instructions) up to a
//! frame budget or a short wait — dynamic batching — and scores them in one frame-encoder
//! pass (identical frames once), answering each job on its own channel. A job whose caller
//! went away (deadline, cancel) is skipped before compute and left out between frame chunks.
use std::path::PathBuf;
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use adapt2reward::config::Precision;
use adapt2reward::model::batch::{BatchRequest, BatchStats};
use adapt2reward::{load_model, Manifest, TrajectoryScore};
use candle_core::{Device, Tensor};
use tokio::sync::oneshot;

use crate::metrics::Metrics;
use crate::status::CallError;

/// Work for the model: N trajectories of T preprocessed frames.
pub struct Job {
    pub instruction: String,
    /// [N·T, 3, H, W] values.
    pub images: Vec<f32>,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<Result<JobOutput, CallError>>,
}

/// What a job gives back.
#[derive(Default)]
pub struct JobOutput {
    pub scores: Vec<TrajectoryScore>,
    pub queue_time: Duration,
    pub compute_time: Duration,
    /// The batch this job was scored in, and its number (the pieces of one request may share
    /// a batch).
    pub batch: BatchStats,
    pub batch_id: u64,
}

impl JobOutput {
    /// Appends the output of the request's next piece: its scores after these; the longest
    /// queue time; the compute time and frames of each batch once (`new_batch`: the piece's
    /// batch is not one an earlier piece was scored in); the largest batch's request count.
    pub fn merge(&mut self, piece: JobOutput, new_batch: bool) {
        self.scores.extend(piece.scores);
        self.queue_time = self.queue_time.max(piece.queue_time);
        if new_batch {
            self.compute_time += piece.compute_time;
            self.batch.frames += piece.batch.frames;
            self.batch.unique_frames += piece.batch.unique_frames;
        }
        self.batch.requests = self.batch.requests.max(piece.batch.requests);
        self.batch_id = piece.batch_id;
    }
}

/// What the loaded model says about itself.
#[derive(Clone)]
pub struct LoadedInfo {
    pub manifest: Manifest,
    pub content_hash: String,
    /// The frame encoder's arithmetic actually in use.
    pub precision: Precision,
}

/// How the workers load the model and batch.
#[derive(Debug, Clone)]
pub struct PoolSettings {
    pub threads: usize,
    pub precision: Precision,
    pub frame_chunk: Option<usize>,
    pub batch_max_frames: usize,
    pub batch_max_wait: Duration,
    pub text_cache_entries: usize,
}

/// Handle to the worker threads.
#[derive(Clone)]
pub struct InferencePool {
    tx: mpsc::Sender<Job>,
    metrics: Metrics,
}

impl InferencePool {
    /// Starts the workers, each loading the model; returns once all are loaded and warm.
    pub fn start(
        model_dir: PathBuf,
        search: Vec<PathBuf>,
        settings: PoolSettings,
        metrics: Metrics,
    ) -> Result<(Self, LoadedInfo), String> {
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let (ready_tx, ready_rx) = mpsc::channel::<Result<LoadedInfo, String>>();
        let threads = settings.threads.max(1);
        for i in 0..threads {
            let rx = rx.clone();
            let ready = ready_tx.clone();
            let dir = model_dir.clone();
            let search = search.clone();
            let settings = settings.clone();
            let metrics = metrics.clone();
            std::thread::Builder::new()
                .name(format!("inference-{i}"))
                .spawn(move || worker(i, dir, search, settings, rx, ready, metrics))
                .map_err(|e| format!("cannot start inference thread: {e}"))?;
        }
        drop(ready_tx);
        let mut info = None;
        for _ in 0..threads {
            match ready_rx.recv() {
                Ok(Ok(i)) => info = Some(i),
                Ok(Err(e)) => return Err(e),
                Err(_) => return Err("inference thread died while loading".into()),
            }
        }
        let info = info.ok_or("no inference thread started")?;
        Ok((Self { tx, metrics }, info))
    }

    /// Queues a job; fails only when the workers are gone.
    pub fn submit(&self, job: Job) -> Result<(), CallError> {
        self.tx.send(job).map_err(|_| CallError::WorkersGone)?;
        self.metrics.queued_jobs.inc();
        Ok(())
    }
}

/// Loads the model at the requested precision (f32 where bf16 cannot run here) and warms it.
fn load(
    index: usize,
    dir: &std::path::Path,
    search: &[PathBuf],
    settings: &PoolSettings,
    device: &Device,
) -> Result<(adapt2reward::LoadedModel, Precision), String> {
    let mut loaded = load_model(dir, search, device)
        .map_err(|e| format!("cannot load model {}: {e}", dir.display()))?;
    // bf16 and bf16x3 need the CPU's bf16 units and oneDNN, int8 oneDNN; without them, f32.
    let support = match settings.precision {
        Precision::Bf16 | Precision::Bf16x3 => Some(adapt2reward::model::onednn::bf16_support()),
        Precision::Int8 => Some(adapt2reward::model::onednn::f32_support()),
        Precision::F32 => None,
    };
    let precision = match support {
        Some(Ok(what)) => {
            tracing::info!(
                worker = index,
                "{} frame encoder on {what}",
                settings.precision
            );
            settings.precision
        }
        Some(Err(why)) => {
            tracing::warn!(
                worker = index,
                "{} unavailable ({why}); using f32",
                settings.precision
            );
            Precision::F32
        }
        None => Precision::F32,
    };
    loaded
        .model
        .prepare_inference(precision)
        .map_err(|e| format!("cannot prepare the frame encoder in {precision}: {e}"))?;
    tracing::info!(
        worker = index,
        %precision,
        backend = loaded.model.frame_encoder.inference_backend().unwrap_or_default(),
        "frame encoder prepared"
    );
    if let Some(c) = settings.frame_chunk {
        loaded.model.config.max_batch_frames = c.max(1);
    }
    loaded
        .model
        .set_text_cache_entries(settings.text_cache_entries);
    let cfg = loaded.model.config.clone();
    // Warm-up: one trajectory through the whole model, and the pools' text features.
    let warm = (|| -> adapt2reward::Result<()> {
        let images = Tensor::zeros(
            (cfg.frames, 3, cfg.image_height, cfg.image_width),
            candle_core::DType::F32,
            device,
        )?;
        let tasks = loaded.model.failure_tasks().to_vec();
        let first = tasks.first().cloned().unwrap_or_else(|| "warm up".into());
        loaded.model.score(&first, &images)?;
        for t in &tasks {
            loaded.model.instruction_features(t)?;
        }
        Ok(())
    })();
    warm.map_err(|e| format!("model warm-up failed: {e}"))?;
    Ok((loaded, precision))
}

/// A batch to score, and the job that arrived while gathering it but would have passed the
/// frame budget (it runs next, alone: a channel cannot take it back).
struct Gathered {
    batch: Vec<Job>,
    overflow: Option<Job>,
}

/// Blocks for one job, then gathers queued jobs until `max_frames` frames or `max_wait`.
fn next_batch(
    rx: &Mutex<mpsc::Receiver<Job>>,
    frame_len: usize,
    max_frames: usize,
    max_wait: Duration,
    metrics: &Metrics,
) -> Option<Gathered> {
    let frames_of = |j: &Job| j.images.len() / frame_len.max(1);
    let guard = rx.lock().ok()?;
    let first = guard.recv().ok()?;
    metrics.queued_jobs.dec();
    let mut frames = frames_of(&first);
    let mut batch = vec![first];
    let until = Instant::now() + max_wait;
    while frames < max_frames {
        let next = match until.checked_duration_since(Instant::now()) {
            Some(left) if !left.is_zero() => guard.recv_timeout(left),
            _ => guard.try_recv().map_err(|_| RecvTimeoutError::Timeout),
        };
        let Ok(job) = next else { break };
        metrics.queued_jobs.dec();
        let n = frames_of(&job);
        if frames + n > max_frames {
            return Some(Gathered {
                batch,
                overflow: Some(job),
            });
        }
        frames += n;
        batch.push(job);
    }
    Some(Gathered {
        batch,
        overflow: None,
    })
}

fn worker(
    index: usize,
    dir: PathBuf,
    search: Vec<PathBuf>,
    settings: PoolSettings,
    rx: Arc<Mutex<mpsc::Receiver<Job>>>,
    ready: mpsc::Sender<Result<LoadedInfo, String>>,
    metrics: Metrics,
) {
    let device = Device::Cpu;
    let t0 = Instant::now();
    let (mut loaded, precision) = match load(index, &dir, &search, &settings, &device) {
        Ok(l) => l,
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let cfg = loaded.model.config.clone();
    let frame_len = 3 * cfg.image_height * cfg.image_width;
    tracing::info!(
        worker = index,
        model_id = %loaded.manifest.model_id,
        %precision,
        chunk = cfg.max_batch_frames,
        seconds = t0.elapsed().as_secs_f64(),
        "model loaded and warm"
    );
    let _ = ready.send(Ok(LoadedInfo {
        manifest: loaded.manifest.clone(),
        content_hash: loaded.content_hash.clone(),
        precision,
    }));
    // Text-cache counts so far (warm-up included), so the metrics count only calls.
    let mut cache_seen = loaded.model.text_cache().stats();
    while let Some(Gathered { batch, overflow }) = next_batch(
        &rx,
        frame_len,
        settings.batch_max_frames.max(1),
        settings.batch_max_wait,
        &metrics,
    ) {
        run_batch(&mut loaded.model, batch, &metrics, &mut cache_seen);
        if let Some(job) = overflow {
            run_batch(&mut loaded.model, vec![job], &metrics, &mut cache_seen);
        }
    }
}

/// Adds the text-cache hits and misses since `seen` to the metrics.
fn count_text_cache(model: &adapt2reward::RewardModel, metrics: &Metrics, seen: &mut (u64, u64)) {
    let (hits, misses) = model.text_cache().stats();
    metrics.text_cache_hits.inc_by(hits.saturating_sub(seen.0));
    metrics
        .text_cache_misses
        .inc_by(misses.saturating_sub(seen.1));
    *seen = (hits, misses);
}

/// Scores `jobs` in one batch and answers each (metrics first, so an answered caller sees
/// them counted).
fn run_batch(
    model: &mut adapt2reward::RewardModel,
    jobs: Vec<Job>,
    metrics: &Metrics,
    cache_seen: &mut (u64, u64),
) {
    let jobs: Vec<Job> = jobs
        .into_iter()
        .filter(|j| {
            let gone = j.reply.is_closed();
            if gone {
                tracing::info!("skipping a job whose caller went away");
            }
            !gone
        })
        .collect();
    if jobs.is_empty() {
        return;
    }
    let frame_values: usize = jobs.iter().map(|j| j.images.len()).sum();
    tracing::info!(
        requests = jobs.len(),
        values = frame_values,
        "batch started"
    );
    static BATCHES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let batch_id = BATCHES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let start = Instant::now();
    let requests: Vec<BatchRequest<'_>> = jobs
        .iter()
        .map(|j| BatchRequest {
            instruction: &j.instruction,
            images: &j.images,
        })
        .collect();
    let cancelled = |i: usize| jobs[i].reply.is_closed();
    let outcome = model.score_batch(&requests, &cancelled);
    let compute_time = start.elapsed();
    count_text_cache(model, metrics, cache_seen);
    match outcome {
        Ok((results, stats)) => {
            metrics.batch_requests.observe(stats.requests as f64);
            metrics.batch_frames.observe(stats.frames as f64);
            tracing::info!(
                requests = stats.requests,
                frames = stats.frames,
                unique_frames = stats.unique_frames,
                ms = compute_time.as_millis() as u64,
                "batch scored"
            );
            for (job, result) in jobs.into_iter().zip(results) {
                let out = match result {
                    None => {
                        tracing::info!("abandoned a job whose caller went away");
                        continue;
                    }
                    Some(Ok(scores)) => Ok(JobOutput {
                        scores,
                        queue_time: start.saturating_duration_since(job.enqueued),
                        compute_time,
                        batch: stats,
                        batch_id,
                    }),
                    Some(Err(e)) => Err(CallError::from(e)),
                };
                let _ = job.reply.send(out);
            }
        }
        Err(e) => {
            tracing::warn!("batch failed: {e}");
            let e = CallError::from(e);
            for job in jobs {
                if !job.reply.is_closed() {
                    let _ = job.reply.send(Err(e.clone()));
                }
            }
        }
    }
}
