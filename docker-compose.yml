# The evaluation stack: the reward server, a MetaWorld visual-MPC evaluation job that scores its
# rollouts through the server over the compose network, and (profile `metrics`) Prometheus
# scraping the server. Build the images first (docker/build.sh), or run it all with one command:
#   docker/stack.sh                      # build, run the job to a results table, tear down
#   docker-compose up --exit-code-from eval   # the same with the images built: exits with the job's status
# Sizes are variables (small defaults that finish in minutes): TASKS (close_drawer … or all),
# VARIANTS, SEEDS, TRIALS, CANDIDATES; RESULTS_DIR is where the tables and plots land.
version: "2.4"
services:
  server:
    image: a2r-server:${A2R_TAG:-latest}
    environment:
      A2R_LOG_FORMAT: json
      A2R_SHUTDOWN_GRACE_SECONDS: "30"
      # Access control: mount a tokens file (one token per line) and name it; the eval job then
      # needs A2R_TOKEN. Health stays open for the health check.
      # A2R_AUTH_TOKENS_FILE: /run/secrets/a2r-tokens
    ports:
      - "127.0.0.1:${A2R_PORT:-50051}:50051"
      - "127.0.0.1:${A2R_METRICS_PORT:-9464}:9464"
    healthcheck:
      test: ["CMD", "a2r-client", "health"]
      interval: 3s
      timeout: 3s
      retries: 3
      start_period: 180s
    stop_grace_period: 40s
  eval:
    image: a2r-sim:${A2R_TAG:-latest}
    depends_on:
      server:
        condition: service_healthy
    user: "${A2R_UID:-10001}:${A2R_GID:-10001}"
    environment:
      A2R_SERVER: server:50051
      RESULTS: /results
      TASKS: ${TASKS:-close_drawer}
      VARIANTS: ${VARIANTS:-test1}
      SEEDS: ${SEEDS:-0}
      TRIALS: ${TRIALS:-2}
      CANDIDATES: ${CANDIDATES:-8}
      HOME: /tmp
      MPLCONFIGDIR: /tmp/matplotlib
    volumes:
      - ${RESULTS_DIR:-./results}:/results
  prometheus:
    profiles: ["metrics"]
    image: a2r-prometheus:${A2R_TAG:-latest}
    depends_on:
      server:
        condition: service_healthy
    ports:
      - "127.0.0.1:${A2R_PROMETHEUS_PORT:-9090}:9090"
