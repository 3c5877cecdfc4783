# syntax=docker/dockerfile:1
# handover-companion: the runtime only (numpy, scipy, pyyaml, pymavlink, safetensors, pyserial,
# aiomqtt, onnxruntime; no torch, no dev or test tools). For linux/amd64 and linux/arm64 (Raspberry Pi 4/5):
#
#   docker buildx build --platform linux/amd64,linux/arm64 -t handover-companion .
#
# Run: docs/deployment.md (host network for UDP MAVLink, --device for a serial port, your
# airframe mounted at /etc/handover-companion/airframe.yaml, a volume for the event log).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---- build: a wheel of the package and of every runtime dependency, for the target platform
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY companion ./companion
# `pip wheel .` resolves [project].dependencies only: extras (train = torch, dev, plot) are not
# asked for, so they are not built
RUN pip wheel --wheel-dir /wheels .

# ---- runtime
FROM ${PYTHON_IMAGE}
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 OPENBLAS_NUM_THREADS=1 \
    PATH=/opt/handover-companion/venv/bin:$PATH

# uid/gid 10001, in dialout (gid 20 on Debian and Raspberry Pi OS alike) for serial ports
RUN groupadd --system --gid 10001 handover \
 && useradd --system --uid 10001 --gid handover --groups dialout \
        --no-create-home --home-dir /nonexistent --shell /usr/sbin/nologin handover

# offline install from the wheels just built: nothing else can come in
RUN --mount=type=bind,from=build,source=/wheels,target=/wheels \
    python -m venv /opt/handover-companion/venv \
 && /opt/handover-companion/venv/bin/pip install --no-index --find-links=/wheels handover-companion \
 && /opt/handover-companion/venv/bin/pip uninstall --yes --quiet setuptools pip

COPY airframes /opt/handover-companion/airframes
COPY models /opt/handover-companion/models

# the event log (kept: a volume), the status file (runtime state), your airframe (mounted)
RUN mkdir -p /var/lib/handover-companion/events /run/handover-companion /etc/handover-companion \
 && chown -R 10001:10001 /var/lib/handover-companion /run/handover-companion \
 && chmod 0750 /var/lib/handover-companion /var/lib/handover-companion/events
VOLUME ["/var/lib/handover-companion"]

# MAVLink from the autopilot (udpin:0.0.0.0:14540); with --network host this is informative
EXPOSE 14540/udp

# numeric, so that runAsNonRoot can check it; no group given, so dialout is kept
USER 10001
# ./airframes/qdrone-base.yaml, the TID base profile the detectors were trained in, is found
# from here, as from the systemd unit's WorkingDirectory
WORKDIR /opt/handover-companion

# `python -m companion.health` is `companion health` without loading the whole CLI (numpy,
# scipy): 0.05 s of CPU a probe instead of 1.5 s. It reads $HANDOVER_STATUS_FILE, as the service.
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-m", "companion.health", "--max-age", "5"]

# The settings: `companion run` reads each HANDOVER_* variable as its option's default. Change
# them with `docker run -e HANDOVER_CONNECTION=serial:/dev/ttyAMA0:921600 ...`; add options
# after the image name (`... handover-companion --dry-run`). Your airframe is not in the image:
# mount it at /etc/handover-companion/airframe.yaml.
ENV HANDOVER_CONNECTION=udpin:0.0.0.0:14540 \
    HANDOVER_AIRFRAME=/etc/handover-companion/airframe.yaml \
    HANDOVER_MODEL=/opt/handover-companion/models/sdp \
    HANDOVER_EVENTS_DIR=/var/lib/handover-companion/events \
    HANDOVER_STATUS_FILE=/run/handover-companion/status.json
ENTRYPOINT ["companion", "run"]
CMD []
