//! The public gRPC API of adapt2reward (`adapt2reward.v1`), generated at build time.

/// `adapt2reward.v1` messages, client and server.
pub mod v1 {
    tonic::include_proto!("adapt2reward.v1");
}

/// Encoded `FileDescriptorSet` of `adapt2reward.v1`, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/adapt2reward_descriptor.bin"));
