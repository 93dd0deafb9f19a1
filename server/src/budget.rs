//! The memory budget: one bound, in bytes, on what the server holds for reward calls — the
//! bytes of request messages as they arrive, then each admitted call's decoded request and its
//! model input (T preprocessed f32 frames per trajectory) while it is queued and scored. A call
//! that would pass the budget gets RESOURCE_EXHAUSTED saying why, at once; nothing waits on
//! memory. Health and reflection calls are not counted, so probes keep answering when it is full.
//!
//! Receiving is counted by a body wrapper on the reward service's requests (`layer`): each data
//! frame takes its bytes from the budget before the message decoder sees it, and gives them back
//! when the body is dropped (once the message is decoded). The admitted call then holds its own
//! share (`Budget::try_hold`) until it answers. Units of 1 KiB keep the semaphore's count small.
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};

use http_body::{Body as HttpBody, Frame, SizeHint};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::body::Body;
use tonic::Status;

use crate::metrics::Metrics;

const UNIT: u64 = 1024;

/// The reward service's path prefix: only its calls are counted.
const COUNTED_PREFIX: &str = "/adapt2reward.v1.RewardService/";

fn units(bytes: u64) -> u64 {
    bytes.div_ceil(UNIT)
}

fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

/// The budget, shared by every call (cheap to clone).
#[derive(Clone)]
pub struct Budget {
    sem: Arc<Semaphore>,
    total: u64,
    peak: Arc<AtomicU64>,
    metrics: Metrics,
}

/// A share of the budget; given back on drop.
pub struct Held {
    permit: Option<OwnedSemaphorePermit>,
    budget: Budget,
}

impl Budget {
    /// A budget of `bytes` (rounded up to whole KiB; at most the semaphore's limit).
    pub fn new(bytes: u64, metrics: Metrics) -> Self {
        let n = units(bytes).clamp(1, Semaphore::MAX_PERMITS as u64);
        metrics.budget_bytes.set((n * UNIT) as i64);
        Self {
            sem: Arc::new(Semaphore::new(n as usize)),
            total: n * UNIT,
            peak: Arc::new(AtomicU64::new(0)),
            metrics,
        }
    }

    /// Bytes held now.
    pub fn in_use(&self) -> u64 {
        self.total - self.sem.available_permits() as u64 * UNIT
    }

    /// The most bytes held at once so far.
    pub fn peak(&self) -> u64 {
        self.peak.load(Ordering::Relaxed)
    }

    fn note_use(&self) {
        let used = self.in_use();
        self.peak.fetch_max(used, Ordering::Relaxed);
        self.metrics.budget_in_use.set(used as i64);
        self.metrics.budget_peak.set(self.peak() as i64);
    }

    /// Takes `bytes` for `what` (a call, or a message being received; described only when it is
    /// refused), or says why it cannot.
    pub fn try_hold(&self, bytes: u64, what: impl FnOnce() -> String) -> Result<Held, Status> {
        let n = units(bytes).max(1);
        let refuse = |why: String| {
            self.metrics.budget_rejections.inc();
            Status::resource_exhausted(why)
        };
        if n * UNIT > self.total {
            return Err(refuse(format!(
                "{} needs {:.1} MiB, more than the server's whole memory budget of {:.1} MiB \
                 (--memory-budget-bytes); send fewer or smaller trajectories per call",
                what(),
                mib(bytes),
                mib(self.total)
            )));
        }
        let permit = u32::try_from(n)
            .ok()
            .and_then(|n| self.sem.clone().try_acquire_many_owned(n).ok())
            .ok_or_else(|| {
                refuse(format!(
                    "the server's memory budget is in use ({:.1} of {:.1} MiB held for calls \
                     being received, queued and scored); {} needs {:.1} MiB more; retry later",
                    mib(self.in_use()),
                    mib(self.total),
                    what(),
                    mib(bytes)
                ))
            })?;
        let held = Held {
            permit: Some(permit),
            budget: self.clone(),
        };
        self.note_use();
        Ok(held)
    }
}

impl Held {
    /// Adds `other`'s share to this one (a share holds its permit until it is dropped).
    fn merge(&mut self, mut other: Held) {
        if let (Some(p), Some(o)) = (&mut self.permit, other.permit.take()) {
            p.merge(o);
        }
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        if self.permit.take().is_some() {
            self.budget.note_use();
        }
    }
}

/// A request body whose data frames are counted against the budget while it lives.
struct Counted {
    inner: Body,
    budget: Budget,
    held: Option<Held>,
    received: u64,
}

impl HttpBody for Counted {
    type Data = bytes::Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        if let Poll::Ready(Some(Ok(frame))) = &polled {
            if let Some(data) = frame.data_ref() {
                let len = data.len() as u64;
                self.received += len;
                let received = self.received;
                let share = self.budget.try_hold(len, || {
                    format!(
                        "the message being received ({:.1} MiB so far)",
                        mib(received)
                    )
                })?;
                match &mut self.held {
                    Some(h) => h.merge(share),
                    slot @ None => *slot = Some(share),
                }
            }
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// Wraps the reward service's request bodies so that what they receive is counted.
pub fn count_request(budget: &Budget, req: http::Request<Body>) -> http::Request<Body> {
    if !req.uri().path().starts_with(COUNTED_PREFIX) {
        return req;
    }
    let budget = budget.clone();
    req.map(|inner| {
        Body::new(Counted {
            inner,
            budget,
            held: None,
            received: 0,
        })
    })
}

/// The layer that applies [`count_request`] to every request of the server.
pub fn layer(
    budget: Budget,
) -> tower::util::MapRequestLayer<impl Fn(http::Request<Body>) -> http::Request<Body> + Clone> {
    tower::util::MapRequestLayer::new(move |req| count_request(&budget, req))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_are_bounded_and_given_back() {
        let b = Budget::new(10 * UNIT, Metrics::new());
        let a = b.try_hold(6 * UNIT, || "a".into()).expect("fits");
        assert_eq!(b.in_use(), 6 * UNIT);
        let e = b
            .try_hold(5 * UNIT, || "call b".into())
            .err()
            .expect("over budget");
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("call b needs"), "{}", e.message());
        let c = b.try_hold(4 * UNIT, || "c".into()).expect("fits exactly");
        assert_eq!(b.in_use(), 10 * UNIT);
        drop(a);
        drop(c);
        assert_eq!(b.in_use(), 0);
        assert_eq!(b.peak(), 10 * UNIT);
        let e = b
            .try_hold(11 * UNIT, || "a huge call".into())
            .err()
            .expect("never fits");
        assert!(
            e.message().contains("whole memory budget"),
            "{}",
            e.message()
        );
    }

    /// Reads the whole body of `path`'s request (8 KiB of data) through the budget layer.
    async fn receive(budget: &Budget, path: &str) -> Result<usize, Status> {
        use http_body_util::BodyExt;
        let body = Body::new(http_body_util::Full::new(bytes::Bytes::from(vec![
            0u8;
            8192
        ])));
        let req = http::Request::builder()
            .uri(path)
            .body(body)
            .expect("request");
        let body = count_request(budget, req).into_body();
        Ok(body.collect().await?.to_bytes().len())
    }

    #[tokio::test]
    async fn only_reward_calls_are_counted_so_probes_answer_when_the_budget_is_full() {
        let b = Budget::new(16 * UNIT, Metrics::new());
        let full = b.try_hold(16 * UNIT, || "everything".into()).expect("fits");
        for open in [
            "/grpc.health.v1.Health/Check",
            "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
        ] {
            assert_eq!(receive(&b, open).await.expect(open), 8192, "{open}");
        }
        let e = receive(&b, "/adapt2reward.v1.RewardService/ScoreTrajectories")
            .await
            .expect_err("a reward call is counted");
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        drop(full);
        let n = receive(&b, "/adapt2reward.v1.RewardService/ScoreTrajectories").await;
        assert_eq!(n.expect("fits once the budget is free"), 8192);
        assert_eq!(b.in_use(), 0, "the body gave its share back");
    }

    #[test]
    fn merged_shares_are_given_back_together() {
        let b = Budget::new(8 * UNIT, Metrics::new());
        let mut h = b.try_hold(UNIT, || "x".into()).expect("fits");
        h.merge(b.try_hold(3 * UNIT, || "y".into()).expect("fits"));
        assert_eq!(b.in_use(), 4 * UNIT);
        drop(h);
        assert_eq!(b.in_use(), 0);
    }
}
