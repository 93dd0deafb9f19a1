//! The `adapt2reward.v1.RewardService` implementation: admission, validation, preprocessing on
//! the blocking pool, inference through the worker queue, timing metadata.
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use adapt2reward::input::InputBuilder;
use adapt2reward_proto::v1::reward_service_server::RewardService;
use adapt2reward_proto::v1::{
    GetModelInfoRequest, ModelInfo, ResponseMetadata, ScoreRequest, ScoreResponse, TrajectoryScore,
};
use futures::Stream;
use tokio::sync::{oneshot, OnceCell, Semaphore};
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status, Streaming};

use crate::budget::Budget;
use crate::metrics::Metrics;
use crate::status::CallError;
use crate::validate::{frame_at, trajectory_len, validate, RequestLimits};
use crate::worker::{InferencePool, Job};

/// Everything a call needs once the model is loaded.
pub struct Ready {
    pub pool: InferencePool,
    pub info: ModelInfo,
    /// The model's T, sampling rule and preprocessing: the engine's one path to model input.
    pub input: InputBuilder,
}

/// Shared state of the service.
pub struct State {
    pub ready: OnceCell<Ready>,
    pub limits: RequestLimits,
    pub admission: Arc<Semaphore>,
    pub max_concurrent: usize,
    /// Sampled frames per pipelined piece of a request (0: no pipelining).
    pub pipeline_frames: usize,
    pub metrics: Metrics,
    pub budget: Budget,
}

/// The service.
#[derive(Clone)]
pub struct RewardSvc {
    pub state: Arc<State>,
}

fn ready(state: &State) -> Result<&Ready, CallError> {
    state.ready.get().ok_or(CallError::Loading)
}

/// Preprocesses trajectories `range` of a request into the model's input (runs on the blocking
/// pool): the sampled frames of each trajectory, decoded, resized and normalised, in parallel.
/// Errors name the trajectory by its index in the request.
fn prepare(
    req: &ScoreRequest,
    range: std::ops::Range<usize>,
    input: &InputBuilder,
) -> Result<Vec<f32>, Status> {
    use rayon::prelude::*;
    let start = range.start;
    let mut images = input.buffer(range.len() * input.slots());
    images
        .par_chunks_mut(input.trajectory_len())
        .zip(req.trajectories[range].par_iter())
        .enumerate()
        .try_for_each(|(i, (slots, t))| {
            input
                .fill_trajectory(
                    trajectory_len(t),
                    |i| frame_at(t, i).map_err(adapt2reward::Error::InvalidInput),
                    slots,
                )
                .map_err(|e| Status::from(CallError::frame(start + i, &e)))
        })?;
    Ok(images)
}

/// The pieces a request of `n` trajectories of `frames` sampled frames is scored in: ranges of
/// trajectories of at most `piece_frames` sampled frames (at least one trajectory each), or
/// one piece when `piece_frames` is 0. Never empty (an empty request is one empty piece, which
/// validation refuses).
pub fn pieces(n: usize, frames: usize, piece_frames: usize) -> Vec<std::ops::Range<usize>> {
    if n == 0 {
        return std::iter::once(0..0).collect();
    }
    let per = if piece_frames == 0 {
        n.max(1)
    } else {
        (piece_frames / frames.max(1)).max(1)
    };
    (0..n).step_by(per).map(|s| s..(s + per).min(n)).collect()
}

/// An admitted call, counted in `a2r_in_flight_requests` until it ends.
struct InFlight<'a> {
    metrics: &'a Metrics,
    _permit: tokio::sync::OwnedSemaphorePermit,
}

impl<'a> InFlight<'a> {
    fn new(metrics: &'a Metrics, permit: tokio::sync::OwnedSemaphorePermit) -> Self {
        metrics.in_flight.inc();
        Self {
            metrics,
            _permit: permit,
        }
    }
}

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.metrics.in_flight.dec();
    }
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
        let permit = self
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
        let _in_flight = InFlight::new(&self.state.metrics, permit);
        let r = ready(&self.state)?;
        // The call's share of the memory budget: its decoded request and its model input.
        let input_bytes = (req.trajectories.len() * r.input.trajectory_len() * 4) as u64;
        let n = req.trajectories.len();
        let _memory = self.state.budget.try_hold(
            prost::Message::encoded_len(&req) as u64 + input_bytes,
            || format!("this call ({n} trajectories)"),
        )?;
        // Validation first (every limit, before any decoding), then the pieces: piece k + 1 is
        // preprocessed on the blocking pool while piece k waits for or runs on the model.
        let req = Arc::new(req);
        let ranges = pieces(n, r.input.slots(), self.state.pipeline_frames);
        let prep = |range: std::ops::Range<usize>, check: bool| {
            let (state, req) = (self.state.clone(), req.clone());
            tokio::task::spawn_blocking(move || {
                if check {
                    validate(&req, &state.limits)?;
                }
                prepare(&req, range, &ready(&state)?.input)
            })
        };
        let mut next = Some(prep(ranges[0].clone(), true));
        let mut replies = Vec::with_capacity(ranges.len());
        let mut prep_time = std::time::Duration::ZERO;
        while let Some(task) = next.take() {
            let waited = Instant::now();
            let images = task
                .await
                .map_err(|e| CallError::Task("preprocessing", e.to_string()))??;
            prep_time += waited.elapsed();
            next = ranges
                .get(replies.len() + 1)
                .map(|range| prep(range.clone(), false));
            let (tx, rx) = oneshot::channel();
            r.pool.submit(Job {
                instruction: req.instruction.clone(),
                images,
                enqueued: Instant::now(),
                reply: tx,
            })?;
            replies.push(rx);
            self.state.metrics.pieces.inc();
        }
        let mut out = crate::worker::JobOutput::default();
        let mut batches = Vec::with_capacity(replies.len());
        for rx in replies {
            let piece = rx.await.map_err(|_| CallError::Dropped)??;
            let new_batch = !batches.contains(&piece.batch_id);
            batches.push(piece.batch_id);
            out.merge(piece, new_batch);
        }
        self.state.metrics.scored(
            out.scores.len(),
            out.scores.len() * r.input.frames(),
            out.queue_time,
            prep_time + out.compute_time,
        );
        let scores = out
            .scores
            .into_iter()
            .map(|s| TrajectoryScore {
                reward: s.reward,
                similarity: s.similarity,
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
                frames_per_trajectory: r.input.frames() as u32,
                batch_requests: out.batch.requests as u32,
                batch_frames: out.batch.frames as u32,
                batch_unique_frames: out.batch.unique_frames as u32,
            }),
            request_id: req.request_id.clone(),
        })
    }
}

/// The gRPC code a call ends with.
fn code_of<T>(res: &Result<T, Status>) -> tonic::Code {
    match res {
        Ok(_) => tonic::Code::Ok,
        Err(s) => s.code(),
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
        self.state
            .metrics
            .request("ScoreTrajectories", code_of(&res));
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
                    Err(status) => Err(crate::decode_errors::as_invalid_argument(status)),
                };
                svc.state.metrics.request("StreamScores", code_of(&res));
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
        let res = ready(&self.state)
            .map(|r| r.info.clone())
            .map_err(Status::from);
        self.state.metrics.request("GetModelInfo", code_of(&res));
        Ok(Response::new(res?))
    }
}

#[cfg(test)]
mod tests {
    use super::pieces;

    #[test]
    fn pieces_cover_the_request_in_order() {
        assert_eq!(pieces(7, 4, 8), vec![0..2, 2..4, 4..6, 6..7]);
        assert_eq!(pieces(7, 4, 0), vec![0..7]);
        // A trajectory larger than a piece is a piece of its own.
        assert_eq!(pieces(3, 16, 8), vec![0..1, 1..2, 2..3]);
        let empty = pieces(0, 4, 8);
        assert_eq!((empty.len(), empty[0].clone()), (1, 0..0));
    }
}
