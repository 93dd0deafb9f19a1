//! Request validation: every bad input becomes INVALID_ARGUMENT with a message naming the
//! problem (and the trajectory and frame it is in). Every frame's size and header are checked
//! here; only the frames the model samples are decoded later (`adapt2reward::input`).
use adapt2reward::preprocess::{check_frame, FrameLimits, FrameRef};
use adapt2reward_proto::v1::{frame, ScoreRequest, Trajectory};
use tonic::Status;

/// Limits applied to each request.
#[derive(Debug, Clone, Copy)]
pub struct RequestLimits {
    pub max_trajectories: u32,
    pub max_frames_per_trajectory: u32,
    pub max_frames_per_request: u32,
    pub frame: FrameLimits,
}

/// Frames in a trajectory (packed or listed).
pub fn trajectory_len(t: &Trajectory) -> usize {
    match &t.packed {
        Some(p) => p.frames as usize,
        None => t.frames.len(),
    }
}

/// Frame `i` of a trajectory (packed or listed); an error for an index past its end or a
/// frame without an image.
pub fn frame_at(t: &Trajectory, i: usize) -> Result<FrameRef<'_>, String> {
    if let Some(p) = &t.packed {
        let size = p.height as usize * p.width as usize * 3;
        let start = i * size;
        let rgb = p
            .rgb8
            .get(start..start + size)
            .ok_or_else(|| format!("packed buffer has no frame {i}"))?;
        return Ok(FrameRef::Raw {
            width: p.width,
            height: p.height,
            rgb,
        });
    }
    let f = t
        .frames
        .get(i)
        .ok_or_else(|| format!("trajectory has no frame {i}"))?;
    match &f.image {
        Some(frame::Image::Encoded(b)) => Ok(FrameRef::Encoded(b)),
        Some(frame::Image::Raw(r)) => Ok(FrameRef::Raw {
            width: r.width,
            height: r.height,
            rgb: &r.rgb8,
        }),
        None => Err("frame has neither `encoded` nor `raw` image".into()),
    }
}

fn check_trajectory(t: &Trajectory, limits: &RequestLimits) -> Result<usize, String> {
    if t.packed.is_some() && !t.frames.is_empty() {
        return Err("has both `frames` and `packed`; send one".into());
    }
    let n = trajectory_len(t);
    if n == 0 {
        return Err("has no frames".into());
    }
    if n > limits.max_frames_per_trajectory as usize {
        return Err(format!(
            "has {n} frames, more than the limit of {}",
            limits.max_frames_per_trajectory
        ));
    }
    if let Some(p) = &t.packed {
        limits
            .frame
            .check(p.width, p.height)
            .map_err(|e| format!("packed frames: {}", e.reason()))?;
        let expected = p.frames as u64 * p.height as u64 * p.width as u64 * 3;
        if p.rgb8.len() as u64 != expected {
            return Err(format!(
                "packed buffer of shape (T={}, H={}, W={}) needs {expected} bytes of RGB8, got {}",
                p.frames,
                p.height,
                p.width,
                p.rgb8.len()
            ));
        }
    }
    Ok(n)
}

/// Validates a request: its instruction, its limits and every frame's size and header.
pub fn validate(req: &ScoreRequest, limits: &RequestLimits) -> Result<(), Status> {
    if req.instruction.trim().is_empty() {
        return Err(Status::invalid_argument("instruction is empty"));
    }
    if req.trajectories.is_empty() {
        return Err(Status::invalid_argument("request has no trajectories"));
    }
    if req.trajectories.len() > limits.max_trajectories as usize {
        return Err(Status::invalid_argument(format!(
            "request has {} trajectories, more than the limit of {} (see GetModelInfo limits)",
            req.trajectories.len(),
            limits.max_trajectories
        )));
    }
    let mut total = 0usize;
    for (ti, t) in req.trajectories.iter().enumerate() {
        let n = check_trajectory(t, limits)
            .map_err(|m| Status::invalid_argument(format!("trajectory {ti}: {m}")))?;
        total += n;
        if total > limits.max_frames_per_request as usize {
            return Err(Status::invalid_argument(format!(
                "request has more than the limit of {} frames in all (see GetModelInfo limits)",
                limits.max_frames_per_request
            )));
        }
        if t.packed.is_none() {
            for fi in 0..n {
                let f = frame_at(t, fi).map_err(|m| {
                    Status::invalid_argument(format!("trajectory {ti}, frame {fi}: {m}"))
                })?;
                check_frame(f, &limits.frame).map_err(|e| {
                    Status::invalid_argument(format!("trajectory {ti}, frame {fi}: {}", e.reason()))
                })?;
            }
        }
    }
    Ok(())
}
