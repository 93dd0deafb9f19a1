//! What the server says about itself: `GetModelInfo`'s answer from the loaded model and the
//! server's limits, and the reflection services.
use adapt2reward::reward_rule::RewardRule;
use adapt2reward::sampling::SamplingRule;
use adapt2reward_proto::v1::{self as pb, FrameSampling, ModelInfo, ServerLimits};

use crate::config::ServerArgs;
use crate::worker::LoadedInfo;

/// The proto value of the model's frame-sampling rule.
fn frame_sampling(rule: SamplingRule) -> FrameSampling {
    match rule {
        SamplingRule::SegmentMiddle => FrameSampling::SegmentMiddle,
        SamplingRule::SegmentEnd => FrameSampling::SegmentEnd,
        SamplingRule::SegmentMiddleWithLast => FrameSampling::SegmentMiddleWithLast,
    }
}

/// The proto value of the model's reward rule.
fn reward_rule(rule: RewardRule) -> pb::RewardRule {
    match rule {
        RewardRule::Similarity => pb::RewardRule::Similarity,
        RewardRule::SuccessProbability => pb::RewardRule::SuccessProbability,
    }
}

/// `GetModelInfo`'s answer.
pub fn model_info(loaded: &LoadedInfo, args: &ServerArgs) -> ModelInfo {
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
        reward: reward_rule(c.reward) as i32,
        views: c.views.as_slice().to_vec(),
    }
}

/// Reflection over the reward service, health, and both reflection versions, so that
/// `grpcurl list` shows the same services whichever version it speaks.
pub fn reflection_builder() -> tonic_reflection::server::Builder<'static> {
    tonic_reflection::server::Builder::configure()
        .include_reflection_service(false)
        .register_encoded_file_descriptor_set(adapt2reward_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET)
}
