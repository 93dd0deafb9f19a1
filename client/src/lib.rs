//! Rust client of the adapt2reward gRPC service: connect, wait for health, read the model's
//! info and limits, and score videos, split into requests that fit the server's limits.
pub mod video;

use std::time::{Duration, Instant};

use adapt2reward_proto::v1::reward_service_client::RewardServiceClient;
use adapt2reward_proto::v1::{
    GetModelInfoRequest, ModelInfo, ScoreRequest, ScoreResponse, TrajectoryScore,
};
use tonic::transport::{Channel, Endpoint};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;
use tonic_health::pb::HealthCheckRequest;

pub use adapt2reward_proto::v1 as proto;
pub use video::{sample_indices, Video};

/// Client errors.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cannot connect to {addr}: {message}")]
    Connect { addr: String, message: String },
    #[error("{}: {}", .0.code(), .0.message())]
    Status(#[from] tonic::Status),
    #[error("video: {0}")]
    Video(String),
    #[error("server not SERVING after {0:?}")]
    Timeout(Duration),
    #[error("{0}")]
    Limits(String),
}

/// Largest message the client sends or accepts by default (the server's limit applies too).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;
/// Bytes kept free in each request for protobuf framing.
const MESSAGE_HEADROOM: usize = 64 * 1024;

/// Scores of a batch, with what the server said about it.
#[derive(Debug, Clone)]
pub struct ScoreBatch {
    pub scores: Vec<TrajectoryScore>,
    pub model_id: String,
    /// Summed over the requests the batch was split into.
    pub queue_time_us: u64,
    pub compute_time_us: u64,
    pub requests: usize,
    /// Each request's metadata, in order (its server-side batch included).
    pub metadata: Vec<proto::ResponseMetadata>,
}

/// A connection to one server.
#[derive(Clone)]
pub struct RewardClient {
    addr: String,
    channel: Channel,
    info: Option<ModelInfo>,
    max_message_bytes: usize,
    /// Send only the frames the server samples (the model's rule and T from GetModelInfo),
    /// saving bandwidth; where the server reports no rule this client knows, every frame is
    /// sent and the server samples. On by default.
    pub sample_client_side: bool,
    /// How idempotent calls are retried while the server is unreachable.
    pub retry: RetryPolicy,
    /// `authorization: Bearer …` sent with every call, for servers with access control.
    token: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
}

fn uri(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    }
}

/// Retries of idempotent calls (`GetModelInfo`, `ScoreTrajectories`, health) while the server
/// cannot be reached ([`is_unreachable`]: restarting, not yet listening, connection lost): up to
/// `attempts` tries in all, sleeping `initial_backoff` after the first failure and
/// `multiplier` times longer after each next one, at most `max_backoff`. `attempts: 1` turns
/// retries off. Other errors are never retried.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    pub attempts: u32,
    pub initial_backoff: Duration,
    pub max_backoff: Duration,
    pub multiplier: f64,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        Self {
            attempts: 5,
            initial_backoff: Duration::from_millis(200),
            max_backoff: Duration::from_secs(3),
            multiplier: 2.0,
        }
    }
}

impl RetryPolicy {
    /// No retries: every error is returned at once.
    pub fn none() -> Self {
        Self {
            attempts: 1,
            ..Self::default()
        }
    }

    /// The sleeps between attempts (`attempts - 1` of them).
    pub fn delays(&self) -> impl Iterator<Item = Duration> + '_ {
        let mut delay = self.initial_backoff;
        (1..self.attempts.max(1)).map(move |_| {
            let d = delay.min(self.max_backoff);
            delay = delay.mul_f64(self.multiplier.max(1.0));
            d
        })
    }

    /// Runs `call`, again after each delay while it fails with UNAVAILABLE.
    pub async fn run<T, F, Fut>(&self, mut call: F) -> Result<T, tonic::Status>
    where
        F: FnMut() -> Fut,
        Fut: std::future::Future<Output = Result<T, tonic::Status>>,
    {
        let mut delays = self.delays();
        loop {
            match call().await {
                Err(s) if is_unreachable(&s) => match delays.next() {
                    Some(d) => {
                        tracing::debug!("{}; retrying in {d:?}", s.message());
                        tokio::time::sleep(d).await
                    }
                    None => return Err(s),
                },
                other => return other,
            }
        }
    }
}

/// Whether a call failed because the server could not be reached: UNAVAILABLE (nothing
/// listens, connection refused), or tonic's "transport error" of a connection that broke under
/// the call (a server killed mid-call), which tonic reports as UNKNOWN.
pub fn is_unreachable(s: &tonic::Status) -> bool {
    match s.code() {
        tonic::Code::Unavailable => true,
        tonic::Code::Unknown => std::error::Error::source(s)
            .is_some_and(|e| e.downcast_ref::<tonic::transport::Error>().is_some()),
        _ => false,
    }
}

fn endpoint(addr: &str) -> Result<Endpoint, ClientError> {
    Endpoint::from_shared(uri(addr))
        .map(|e| e.connect_timeout(Duration::from_secs(5)))
        .map_err(|e| ClientError::Connect {
            addr: addr.into(),
            message: e.to_string(),
        })
}

impl RewardClient {
    fn with_channel(addr: &str, channel: Channel) -> Self {
        Self {
            addr: addr.to_string(),
            channel,
            info: None,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            sample_client_side: true,
            retry: RetryPolicy::default(),
            token: None,
        }
    }

    /// Sends `token` as a bearer token with every call (servers started with
    /// `--auth-tokens-file` / `A2R_AUTH_TOKENS`).
    pub fn with_token(mut self, token: &str) -> Result<Self, ClientError> {
        let value =
            format!("Bearer {}", token.trim())
                .parse()
                .map_err(|_| ClientError::Connect {
                    addr: self.addr.clone(),
                    message: "the token is not valid header text".into(),
                })?;
        self.token = Some(value);
        Ok(self)
    }

    /// `msg` as a request carrying this client's token, if it has one.
    pub fn request<T>(&self, msg: T) -> tonic::Request<T> {
        let mut req = tonic::Request::new(msg);
        if let Some(t) = &self.token {
            req.metadata_mut().insert("authorization", t.clone());
        }
        req
    }

    /// Connects lazily (the first call connects), so it works while the server starts.
    pub fn connect_lazy(addr: &str) -> Result<Self, ClientError> {
        Ok(Self::with_channel(addr, endpoint(addr)?.connect_lazy()))
    }

    /// Connects lazily over TLS: `ca_pem` is the CA that signed the server's certificate,
    /// `domain` the name the certificate is for (default: the host of `addr`), `identity` a
    /// client certificate and key (PEM) for servers that require mutual TLS.
    pub fn connect_lazy_tls(
        addr: &str,
        ca_pem: &[u8],
        domain: Option<&str>,
        identity: Option<(&[u8], &[u8])>,
    ) -> Result<Self, ClientError> {
        use tonic::transport::{Certificate, ClientTlsConfig, Identity};
        let https = if addr.contains("://") {
            addr.replacen("http://", "https://", 1)
        } else {
            format!("https://{addr}")
        };
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca_pem));
        if let Some(d) = domain {
            tls = tls.domain_name(d);
        }
        if let Some((cert, key)) = identity {
            tls = tls.identity(Identity::from_pem(cert, key));
        }
        let err = |e: tonic::transport::Error| ClientError::Connect {
            addr: addr.into(),
            message: format!("TLS: {e}"),
        };
        let channel = endpoint(&https)?
            .tls_config(tls)
            .map_err(err)?
            .connect_lazy();
        Ok(Self::with_channel(addr, channel))
    }

    /// Connects now.
    pub async fn connect(addr: &str) -> Result<Self, ClientError> {
        let channel = endpoint(addr)?
            .connect()
            .await
            .map_err(|e| ClientError::Connect {
                addr: addr.into(),
                message: e.to_string(),
            })?;
        Ok(Self::with_channel(addr, channel))
    }

    pub fn address(&self) -> &str {
        &self.addr
    }

    /// The generated gRPC client, for calls this wrapper does not cover.
    pub fn raw(&self) -> RewardServiceClient<Channel> {
        RewardServiceClient::new(self.channel.clone())
            .max_decoding_message_size(self.max_message_bytes)
            .max_encoding_message_size(self.max_message_bytes)
    }

    async fn health_once(&self) -> Result<ServingStatus, tonic::Status> {
        let mut h = HealthClient::new(self.channel.clone());
        let r = h
            .check(self.request(HealthCheckRequest {
                service: String::new(),
            }))
            .await?;
        Ok(ServingStatus::try_from(r.into_inner().status).unwrap_or(ServingStatus::Unknown))
    }

    /// `grpc.health.v1` status of the whole server (service ""), retried by `self.retry`.
    pub async fn health(&self) -> Result<ServingStatus, ClientError> {
        Ok(self.retry.run(|| self.health_once()).await?)
    }

    /// Polls health until SERVING or `timeout`.
    pub async fn wait_for_health(&self, timeout: Duration) -> Result<(), ClientError> {
        let start = Instant::now();
        loop {
            if let Ok(ServingStatus::Serving) = self.health_once().await {
                return Ok(());
            }
            if start.elapsed() >= timeout {
                return Err(ClientError::Timeout(timeout));
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// The model's info and the server's limits (fetched once).
    pub async fn info(&mut self) -> Result<ModelInfo, ClientError> {
        if let Some(i) = &self.info {
            return Ok(i.clone());
        }
        let raw = self.raw();
        let i = self
            .retry
            .run(|| {
                let (mut raw, req) = (raw.clone(), self.request(GetModelInfoRequest {}));
                async move { raw.get_model_info(req).await }
            })
            .await?
            .into_inner();
        self.info = Some(i.clone());
        Ok(i)
    }

    /// Scores `videos` against `instruction`; returns one score per video, in order.
    pub async fn score(
        &mut self,
        instruction: &str,
        videos: &[Video],
    ) -> Result<Vec<TrajectoryScore>, ClientError> {
        Ok(self.score_batch(instruction, videos).await?.scores)
    }

    /// As `score`, with the server's metadata.
    pub async fn score_batch(
        &mut self,
        instruction: &str,
        videos: &[Video],
    ) -> Result<ScoreBatch, ClientError> {
        let info = self.info().await?;
        let t = info.frames_per_trajectory as usize;
        // `sampling()` reads a value newer than this client as UNSPECIFIED: send every frame.
        let rule = info.sampling();
        let videos: Vec<Video> = if self.sample_client_side && t > 0 {
            videos
                .iter()
                .map(|v| v.sampled_by(rule, t).unwrap_or_else(|| v.clone()))
                .collect()
        } else {
            videos.to_vec()
        };
        let limits = info.limits.unwrap_or_default();
        let chunks = split(&videos, &limits, self.max_message_bytes)?;
        let mut out = ScoreBatch {
            scores: Vec::with_capacity(videos.len()),
            model_id: info.model_id.clone(),
            queue_time_us: 0,
            compute_time_us: 0,
            requests: 0,
            metadata: Vec::new(),
        };
        let raw = self.raw();
        for range in chunks {
            let req = ScoreRequest {
                instruction: instruction.to_string(),
                trajectories: videos[range].iter().map(Video::to_trajectory).collect(),
                request_id: String::new(),
            };
            // Scoring is idempotent: a call lost to an outage is sent again.
            let r: ScoreResponse = self
                .retry
                .run(|| {
                    let (mut raw, req) = (raw.clone(), self.request(req.clone()));
                    async move { raw.score_trajectories(req).await }
                })
                .await?
                .into_inner();
            if let Some(m) = r.metadata {
                out.queue_time_us += m.queue_time_us;
                out.compute_time_us += m.compute_time_us;
                out.model_id = m.model_id.clone();
                out.metadata.push(m);
            }
            out.scores.extend(r.scores);
            out.requests += 1;
        }
        Ok(out)
    }
}

/// Splits videos into consecutive ranges that respect the server's limits.
pub fn split(
    videos: &[Video],
    limits: &proto::ServerLimits,
    client_max_bytes: usize,
) -> Result<Vec<std::ops::Range<usize>>, ClientError> {
    let max_traj = (limits.max_trajectories_per_request as usize).max(1);
    let max_frames = if limits.max_frames_per_request == 0 {
        usize::MAX
    } else {
        limits.max_frames_per_request as usize
    };
    let server_bytes = if limits.max_message_bytes == 0 {
        usize::MAX
    } else {
        limits.max_message_bytes as usize
    };
    let max_bytes = server_bytes
        .min(client_max_bytes)
        .saturating_sub(MESSAGE_HEADROOM);
    let mut out = Vec::new();
    let (mut start, mut frames, mut bytes) = (0usize, 0usize, 0usize);
    for (i, v) in videos.iter().enumerate() {
        let (vf, vb) = (v.len(), v.byte_len() + 64 + 16 * v.len());
        if vf > max_frames || vb > max_bytes {
            return Err(ClientError::Limits(format!(
                "video {i} alone ({vf} frames, {vb} bytes) exceeds the server's limits"
            )));
        }
        if i > start
            && (i - start >= max_traj || frames + vf > max_frames || bytes + vb > max_bytes)
        {
            out.push(start..i);
            start = i;
            frames = 0;
            bytes = 0;
        }
        frames += vf;
        bytes += vb;
    }
    if start < videos.len() {
        out.push(start..videos.len());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn packed(frames: usize) -> Video {
        Video::Packed {
            frames,
            height: 2,
            width: 2,
            data: vec![0; frames * 12],
        }
    }

    #[test]
    fn split_by_trajectories_frames_and_bytes() {
        let videos: Vec<Video> = (0..5).map(|_| packed(4)).collect();
        let mut limits = proto::ServerLimits {
            max_message_bytes: 0,
            max_trajectories_per_request: 2,
            max_frames_per_trajectory: 100,
            max_frames_per_request: 1000,
            max_frame_pixels: 100,
            max_frame_side: 10,
        };
        let r = split(&videos, &limits, usize::MAX).expect("split");
        assert_eq!(r, vec![0..2, 2..4, 4..5]);
        limits.max_trajectories_per_request = 100;
        limits.max_frames_per_request = 12;
        let r = split(&videos, &limits, usize::MAX).expect("split");
        assert_eq!(r, vec![0..3, 3..5]);
        limits.max_frames_per_request = 3;
        assert!(split(&videos, &limits, usize::MAX).is_err());
    }
}
