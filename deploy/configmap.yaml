# Server settings (the environment variables of `a2r-server --help`). Limits sized for the
# VMPC-shaped request: 300 rollouts x 4 raw 180x120 frames = 78 MB in one message.
apiVersion: v1
kind: ConfigMap
metadata:
  name: a2r-server
  labels:
    app.kubernetes.io/name: a2r-server
data:
  A2R_ADDR: "0.0.0.0:50051"
  A2R_METRICS_ADDR: "0.0.0.0:9464"
  A2R_MODEL_DIR: "/models/adapt2reward-metaworld"
  A2R_BACKBONES: "/models/backbones"
  # bf16 on nodes with AMX-BF16/AVX512-BF16 (f32 elsewhere, with a warning); "int8" trades
  # noisier rewards for 1.3-1.4x f32's throughput on AVX2-only nodes (README, Measured).
  A2R_PRECISION: "bf16"
  A2R_MAX_MESSAGE_BYTES: "268435456"
  A2R_MAX_TRAJECTORIES: "1024"
  A2R_MAX_CONCURRENT_REQUESTS: "64"
  A2R_BATCH_MAX_FRAMES: "1024"
  A2R_BATCH_MAX_WAIT_MS: "2"
  A2R_TEXT_CACHE_ENTRIES: "256"
  A2R_SHUTDOWN_GRACE_SECONDS: "30"
  A2R_LOG_FORMAT: "json"
