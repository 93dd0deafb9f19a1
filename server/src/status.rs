//! What can go wrong with a call after it is admitted, and the one mapping from it to a gRPC
//! status: bad input is INVALID_ARGUMENT, a server that is loading or stopping is UNAVAILABLE,
//! anything else is INTERNAL. Engine errors arrive typed (`adapt2reward::Error`), not as text.
use std::sync::Arc;

use adapt2reward::input::FrameError;
use tonic::Status;

/// Why a call failed on its way through preprocessing and the inference workers.
#[derive(Debug, Clone, thiserror::Error)]
pub enum CallError {
    /// A frame of a trajectory could not become model input.
    #[error("trajectory {trajectory}, frame {frame}: {reason}")]
    Frame {
        trajectory: usize,
        frame: usize,
        reason: String,
    },
    /// The engine failed on the call's work (shared by every job of a failed batch).
    #[error("{0}")]
    Engine(Arc<adapt2reward::Error>),
    /// The inference workers have stopped (the server is shutting down).
    #[error("inference workers have stopped")]
    WorkersGone,
    /// A worker dropped the job without answering.
    #[error("inference worker dropped the request")]
    Dropped,
    /// A blocking task (preprocessing) failed to run to its end.
    #[error("{0} task failed: {1}")]
    Task(&'static str, String),
    /// The model is not loaded yet.
    #[error("the model is still loading; watch grpc.health.v1")]
    Loading,
}

impl CallError {
    /// The error of trajectory `trajectory`'s frame.
    pub fn frame(trajectory: usize, e: &FrameError) -> Self {
        CallError::Frame {
            trajectory,
            frame: e.frame,
            reason: e.reason(),
        }
    }
}

impl From<adapt2reward::Error> for CallError {
    fn from(e: adapt2reward::Error) -> Self {
        CallError::Engine(Arc::new(e))
    }
}

/// The gRPC status of an engine error: the caller's input is INVALID_ARGUMENT, the rest INTERNAL.
pub fn engine_status(e: &adapt2reward::Error) -> Status {
    match e {
        adapt2reward::Error::InvalidInput(m) => Status::invalid_argument(m.clone()),
        other => Status::internal(format!("inference failed: {other}")),
    }
}

impl From<CallError> for Status {
    fn from(e: CallError) -> Self {
        match &e {
            CallError::Frame { .. } => Status::invalid_argument(e.to_string()),
            CallError::Engine(inner) => engine_status(inner),
            CallError::WorkersGone | CallError::Loading => Status::unavailable(e.to_string()),
            CallError::Dropped | CallError::Task(..) => Status::internal(e.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;

    #[test]
    fn each_error_has_its_code() {
        let bad = CallError::from(adapt2reward::Error::InvalidInput(
            "instruction is odd".into(),
        ));
        let s = Status::from(bad);
        assert_eq!(s.code(), Code::InvalidArgument);
        assert_eq!(s.message(), "instruction is odd");
        let s = Status::from(CallError::from(adapt2reward::Error::Candle(
            candle_core::Error::Msg("shape".into()),
        )));
        assert_eq!(s.code(), Code::Internal);
        assert!(
            s.message().starts_with("inference failed: "),
            "{}",
            s.message()
        );
        let frame = CallError::Frame {
            trajectory: 2,
            frame: 7,
            reason: "undecodable image".into(),
        };
        let s = Status::from(frame);
        assert_eq!(s.code(), Code::InvalidArgument);
        assert_eq!(s.message(), "trajectory 2, frame 7: undecodable image");
        assert_eq!(
            Status::from(CallError::WorkersGone).code(),
            Code::Unavailable
        );
        assert_eq!(Status::from(CallError::Loading).code(), Code::Unavailable);
        assert_eq!(Status::from(CallError::Dropped).code(), Code::Internal);
    }
}
