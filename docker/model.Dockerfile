# a2r-model: only the model directories and the hash-pinned backbones, at
# /opt/adapt2reward/models, for Kubernetes' init container (deploy/deployment.yaml copies them
# into the pod's volume) or `docker run -v`: the model ships apart from the server.
ARG BASE=a2r-debian:bookworm
FROM ${BASE}
COPY --chown=root:root docker/stage/models/ /opt/adapt2reward/models/
USER 10001:10001
CMD ["ls", "-R", "/opt/adapt2reward/models"]
