# a2r-sim: the Python client and the MetaWorld simulators (MuJoCo with headless EGL rendering on
# Mesa) for the evaluation jobs of the compose stack. Dependencies (exact pins) before sources.
ARG BASE=a2r-debian:bookworm
FROM ${BASE}
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends python3 python3-venv \
      libegl1 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 >/dev/null \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --user-group --create-home --home-dir /home/a2r a2r \
 && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    MUJOCO_GL=egl \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt \
    REQUESTS_CA_BUNDLE=/etc/ssl/certs/ca-certificates.crt
COPY client/python/requirements.txt client/python/requirements-sim.txt /src/client/python/
RUN pip install -q --no-cache-dir -r /src/client/python/requirements.txt \
      -r /src/client/python/requirements-sim.txt
COPY client/python/ /src/client/python/
RUN pip install -q --no-cache-dir --no-deps /src/client/python
COPY docker/eval-job.sh /usr/local/bin/a2r-eval-job
USER 10001:10001
WORKDIR /home/a2r
ENTRYPOINT ["a2r-eval-job"]
