# a2r-server: the reward service. A small runtime (Debian + libdnnl2 for the bf16 frame
# encoder), a non-root user, the release binaries built on the host (docker/build.sh stages
# them, so the image build takes seconds), and the default model with its hash-pinned
# backbones baked in at /opt/adapt2reward/models. Mount another model over it, or point
# A2R_MODEL_DIR at a volume; the server checks every weights file by sha256 at start-up.
ARG BASE=a2r-debian:bookworm
FROM ${BASE}
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends libdnnl2 >/dev/null \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --user-group --home-dir /nonexistent --no-create-home a2r
ENV A2R_ADDR=0.0.0.0:50051 \
    A2R_METRICS_ADDR=0.0.0.0:9464 \
    A2R_MODEL_DIR=/opt/adapt2reward/models/adapt2reward-metaworld \
    A2R_BACKBONES=/opt/adapt2reward/models/backbones \
    A2R_HOME=/tmp/adapt2reward \
    A2R_SERVER=127.0.0.1:50051
# Large, rarely changing files first, the binaries last.
COPY --chown=root:root docker/stage/models/ /opt/adapt2reward/models/
COPY --chown=root:root docker/stage/bin/a2r-server docker/stage/bin/a2r-client /usr/local/bin/
USER 10001:10001
EXPOSE 50051 9464
HEALTHCHECK --interval=5s --timeout=3s --start-period=120s --retries=3 \
  CMD ["a2r-client", "health"]
# The server is PID 1 and drains on SIGTERM itself (NOT_SERVING, in-flight calls finish, exit 0).
STOPSIGNAL SIGTERM
ENTRYPOINT ["a2r-server"]
