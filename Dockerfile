# PhenoRig agent image for arm64 boards (Raspberry Pi 4/5, Jetson) and amd64.
#   docker buildx build --platform linux/arm64,linux/amd64 -t phenorig-agent .
#   docker run --rm --network host -v "$PWD/config:/config:ro" -v phenorig-data:/data \
#       --device /dev/ttyUSB0 --device /dev/video0 \
#       -v /dev/bus/usb:/dev/bus/usb --device-cgroup-rule='c 189:* rmw' \
#       phenorig-agent run --config /config/rig.toml
# Serial gantries/turntables: --device /dev/ttyUSB0 (or /dev/serial/by-id/...); UVC cameras:
# --device /dev/video0; Luxonis OAK: the USB bus and cgroup rule above (the OAK re-enumerates on boot);
# GPIO strobes: --device /dev/gpiochip0. --network host lets Zenoh reach the host recorder.
# Extras: only the camera libraries the rig uses (`oak` adds depthai, ~240 MB):
#   docker buildx build --build-arg EXTRAS=gpio,oak ...
# /dev/shm: Docker's default 64 MB tmpfs is enough; where it is missing or read-only the agent turns
# Zenoh's shared-memory transport off instead of failing.
FROM python:3.11-slim-bookworm
ARG EXTRAS=gpio

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1

# libusb for depthai; libgl-free OpenCV (headless wheel) needs libglib only
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 1000 --groups dialout,video,plugdev phenorig 2>/dev/null \
 || useradd --create-home --uid 1000 phenorig

WORKDIR /opt/phenorig
COPY pyproject.toml README.md ./
COPY agent ./agent
COPY host/__init__.py ./host/__init__.py
COPY config ./config
# The agent and its hardware extras only: the host's heavy libraries never go on the board.
RUN pip install ".[${EXTRAS}]"

# Spool and journal live on a volume so that nothing is lost across container restarts.
RUN mkdir -p /data /config && chown phenorig:phenorig /data
VOLUME ["/data", "/config"]
ENV HOME=/data

USER phenorig
EXPOSE 7447 8080
# Healthy = the agent answers its own status query over Zenoh and reports every device ok.
HEALTHCHECK --interval=30s --timeout=10s --start-period=60s --retries=3 \
    CMD ["python", "-m", "agent", "health", "--config", "/config/rig.toml"]
ENTRYPOINT ["python", "-m", "agent"]
CMD ["run", "--config", "/config/rig.toml"]
