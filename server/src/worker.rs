//! Inference off the async runtime: worker threads, each owning a copy of the model, fed by a
//! queue of jobs. A job whose caller went away (deadline, cancel) is skipped before compute and
//! abandoned between frame chunks.
use std::path::PathBuf;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use adapt2reward::{load_model, Manifest, TrajectoryScore};
use candle_core::{Device, Tensor};
use tokio::sync::oneshot;

/// Work for the model: N trajectories of T preprocessed frames.
pub struct Job {
    pub instruction: String,
    /// [N·T, 3, H, W] values.
    pub images: Vec<f32>,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<Result<JobOutput, String>>,
}

/// What a job gives back.
pub struct JobOutput {
    pub scores: Vec<TrajectoryScore>,
    pub queue_time: Duration,
    pub compute_time: Duration,
}

/// What the loaded model says about itself.
#[derive(Clone)]
pub struct LoadedInfo {
    pub manifest: Manifest,
    pub content_hash: String,
}

/// Handle to the worker threads.
#[derive(Clone)]
pub struct InferencePool {
    tx: mpsc::Sender<Job>,
}

impl InferencePool {
    /// Starts `threads` workers, each loading the model; returns once all are loaded and warm.
    pub fn start(
        model_dir: PathBuf,
        search: Vec<PathBuf>,
        threads: usize,
    ) -> Result<(Self, LoadedInfo), String> {
        let (tx, rx) = mpsc::channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        let (ready_tx, ready_rx) = mpsc::channel::<Result<LoadedInfo, String>>();
        for i in 0..threads.max(1) {
            let rx = rx.clone();
            let ready = ready_tx.clone();
            let dir = model_dir.clone();
            let search = search.clone();
            std::thread::Builder::new()
                .name(format!("inference-{i}"))
                .spawn(move || worker(i, dir, search, rx, ready))
                .map_err(|e| format!("cannot start inference thread: {e}"))?;
        }
        drop(ready_tx);
        let mut info = None;
        for _ in 0..threads.max(1) {
            match ready_rx.recv() {
                Ok(Ok(i)) => info = Some(i),
                Ok(Err(e)) => return Err(e),
                Err(_) => return Err("inference thread died while loading".into()),
            }
        }
        let info = info.ok_or("no inference thread started")?;
        Ok((Self { tx }, info))
    }

    /// Queues a job; fails only when the workers are gone.
    pub fn submit(&self, job: Job) -> Result<(), String> {
        self.tx
            .send(job)
            .map_err(|_| "inference workers have stopped".to_string())
    }
}

fn worker(
    index: usize,
    dir: PathBuf,
    search: Vec<PathBuf>,
    rx: Arc<Mutex<mpsc::Receiver<Job>>>,
    ready: mpsc::Sender<Result<LoadedInfo, String>>,
) {
    let device = Device::Cpu;
    let t0 = Instant::now();
    let mut loaded = match load_model(&dir, &search, &device) {
        Ok(l) => l,
        Err(e) => {
            let _ = ready.send(Err(format!("cannot load model {}: {e}", dir.display())));
            return;
        }
    };
    let cfg = loaded.model.config.clone();
    // Warm-up: one trajectory through the whole model, and the pools' text features.
    let warm = (|| -> adapt2reward::Result<()> {
        let images = Tensor::zeros(
            (cfg.frames, 3, cfg.image_height, cfg.image_width),
            candle_core::DType::F32,
            &device,
        )?;
        let tasks = loaded.model.failure_tasks().to_vec();
        let first = tasks.first().cloned().unwrap_or_else(|| "warm up".into());
        loaded.model.score(&first, &images)?;
        for t in &tasks {
            loaded.model.instruction_features(t)?;
        }
        Ok(())
    })();
    if let Err(e) = warm {
        let _ = ready.send(Err(format!("model warm-up failed: {e}")));
        return;
    }
    tracing::info!(
        worker = index,
        model_id = %loaded.manifest.model_id,
        seconds = t0.elapsed().as_secs_f64(),
        "model loaded and warm"
    );
    let _ = ready.send(Ok(LoadedInfo {
        manifest: loaded.manifest.clone(),
        content_hash: loaded.content_hash.clone(),
    }));
    loop {
        let job = {
            let Ok(guard) = rx.lock() else { return };
            match guard.recv() {
                Ok(j) => j,
                Err(_) => return,
            }
        };
        if job.reply.is_closed() {
            tracing::info!("skipping a job whose caller went away");
            continue;
        }
        let queue_time = job.enqueued.elapsed();
        let n_frames = job.images.len() / (3 * cfg.image_height * cfg.image_width);
        tracing::info!(frames = n_frames, "job started");
        let start = Instant::now();
        let result = Tensor::from_vec(
            job.images,
            (n_frames, 3, cfg.image_height, cfg.image_width),
            &device,
        )
        .map_err(adapt2reward::Error::from)
        .and_then(|images| {
            let reply = &job.reply;
            loaded
                .model
                .score_cancellable(&job.instruction, &images, &|| reply.is_closed())
        });
        let out = match result {
            Ok(scores) => Ok(JobOutput {
                scores,
                queue_time,
                compute_time: start.elapsed(),
            }),
            Err(e) => {
                if job.reply.is_closed() {
                    tracing::info!("abandoned a job whose caller went away");
                    continue;
                }
                Err(e.to_string())
            }
        };
        let _ = job.reply.send(out);
    }
}
