//! The `adapt2reward.v1.RewardService` implementation: admission, validation, preprocessing on
//! the blocking pool, inference through the worker queue, timing metadata.
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use adapt2reward::preprocess::Preprocessor;
use adapt2reward::sampling::SamplingRule;
use adapt2reward_proto::v1::reward_service_server::RewardService;
use adapt2reward_proto::v1::{
    GetModelInfoRequest, ModelInfo, ResponseMetadata, ScoreRequest, ScoreResponse, TrajectoryScore,
};
use futures::Stream;
use tokio::sync::{oneshot, OnceCell, Semaphore};
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use crate::validate::{sampled_index, trajectory_len, validate, RequestLimits};
use crate::worker::{InferencePool, Job};

/// Everything a call needs once the model is loaded.
pub struct Ready {
    pub pool: InferencePool,
    pub info: ModelInfo,
    pub preprocessor: Preprocessor,
    /// The model's T and the rule that picks those frames from a trajectory.
    pub frames: usize,
    pub sampling: SamplingRule,
}

/// Shared state of the service.
pub struct State {
    pub ready: OnceCell<Ready>,
    pub limits: RequestLimits,
    pub admission: Arc<Semaphore>,
    pub max_concurrent: usize,
}

/// The service.
#[derive(Clone)]
pub struct RewardSvc {
    pub state: Arc<State>,
}

fn ready(state: &State) -> Result<&Ready, Status> {
    state
        .ready
        .get()
        .ok_or_else(|| Status::unavailable("the model is still loading; watch grpc.health.v1"))
}

/// Validates and preprocesses a request into the model's input (runs on the blocking pool).
fn prepare(
    req: &ScoreRequest,
    pre: &Preprocessor,
    rule: SamplingRule,
    frames: usize,
    limits: &RequestLimits,
) -> Result<Vec<f32>, Status> {
    use rayon::prelude::*;
    let sampled = validate(req, rule, frames, limits)?;
    let per = pre.frame_len();
    let mut images = vec![0f32; sampled.len() * frames * per];
    images
        .par_chunks_mut(frames * per)
        .zip(sampled.par_iter())
        .enumerate()
        .try_for_each(|(ti, (slots, t))| {
            for (k, (f, slot)) in t.frames.iter().zip(slots.chunks_mut(per)).enumerate() {
                pre.frame_into(*f, slot).map_err(|e| {
                    let n = trajectory_len(&req.trajectories[ti]);
                    let s = e.to_string();
                    let s = s.strip_prefix("invalid input: ").unwrap_or(&s).to_string();
                    Status::invalid_argument(format!(
                        "trajectory {ti}, frame {}: {s}",
                        sampled_index(rule, n, frames, k)
                    ))
                })?;
            }
            Ok::<(), Status>(())
        })?;
    Ok(images)
}

/// Logs a call whose future was dropped before it finished (deadline passed or cancelled):
/// everything it had not yet done is dropped with it.
struct DropGuard {
    done: bool,
    trajectories: usize,
}

impl Drop for DropGuard {
    fn drop(&mut self) {
        if !self.done {
            tracing::info!(
                trajectories = self.trajectories,
                "caller went away (deadline or cancel); its work is dropped"
            );
        }
    }
}

impl RewardSvc {
    /// Scores one request end to end.
    pub async fn score(&self, req: ScoreRequest) -> Result<ScoreResponse, Status> {
        let mut guard = DropGuard {
            done: false,
            trajectories: req.trajectories.len(),
        };
        let res = self.score_inner(req).await;
        guard.done = true;
        res
    }

    async fn score_inner(&self, req: ScoreRequest) -> Result<ScoreResponse, Status> {
        let _permit = self
            .state
            .admission
            .clone()
            .try_acquire_owned()
            .map_err(|_| {
                Status::resource_exhausted(format!(
                    "server is at its limit of {} concurrent requests; retry later",
                    self.state.max_concurrent
                ))
            })?;
        let r = ready(&self.state)?;
        let start = Instant::now();
        let state = self.state.clone();
        let (req, images) = tokio::task::spawn_blocking(move || {
            let r = state
                .ready
                .get()
                .ok_or_else(|| Status::unavailable("model not loaded"))?;
            let images = prepare(&req, &r.preprocessor, r.sampling, r.frames, &state.limits)?;
            Ok::<_, Status>((req, images))
        })
        .await
        .map_err(|e| Status::internal(format!("preprocessing task failed: {e}")))??;
        let prep_time = start.elapsed();
        let (tx, rx) = oneshot::channel();
        r.pool
            .submit(Job {
                instruction: req.instruction.clone(),
                images,
                enqueued: Instant::now(),
                reply: tx,
            })
            .map_err(Status::unavailable)?;
        let out = rx
            .await
            .map_err(|_| Status::internal("inference worker dropped the request"))?
            .map_err(|e| Status::internal(format!("inference failed: {e}")))?;
        let scores = out
            .scores
            .into_iter()
            .map(|s| TrajectoryScore {
                reward: s.reward,
                success_probability: s.success_probability,
                failure_similarities: s.failure_similarities,
            })
            .collect();
        Ok(ScoreResponse {
            scores,
            metadata: Some(ResponseMetadata {
                model_id: r.info.model_id.clone(),
                queue_time_us: out.queue_time.as_micros() as u64,
                compute_time_us: (prep_time + out.compute_time).as_micros() as u64,
                frames_per_trajectory: r.frames as u32,
                batch_requests: out.batch.requests as u32,
                batch_frames: out.batch.frames as u32,
                batch_unique_frames: out.batch.unique_frames as u32,
            }),
            request_id: req.request_id,
        })
    }
}

type ScoreStream = Pin<Box<dyn Stream<Item = Result<ScoreResponse, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl RewardService for RewardSvc {
    async fn score_trajectories(
        &self,
        request: Request<ScoreRequest>,
    ) -> Result<Response<ScoreResponse>, Status> {
        let req = request.into_inner();
        let n = req.trajectories.len();
        let t0 = Instant::now();
        let res = self.score(req).await;
        match &res {
            Ok(_) => tracing::info!(
                trajectories = n,
                ms = t0.elapsed().as_millis() as u64,
                "scored"
            ),
            Err(s) => tracing::warn!(code = ?s.code(), message = s.message(), "score rejected"),
        }
        res.map(Response::new)
    }

    type StreamScoresStream = ScoreStream;

    async fn stream_scores(
        &self,
        request: Request<Streaming<ScoreRequest>>,
    ) -> Result<Response<Self::StreamScoresStream>, Status> {
        ready(&self.state)?;
        let mut inbound = request.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel::<Result<ScoreResponse, Status>>(4);
        let svc = self.clone();
        tokio::spawn(async move {
            while let Some(msg) = inbound.next().await {
                let res = match msg {
                    Ok(req) => svc.score(req).await,
                    Err(status) => Err(status),
                };
                let stop = res.is_err();
                if tx.send(res).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn get_model_info(
        &self,
        _request: Request<GetModelInfoRequest>,
    ) -> Result<Response<ModelInfo>, Status> {
        Ok(Response::new(ready(&self.state)?.info.clone()))
    }
}
