# Image of the camera machine: perception and grasping with torch on CUDA.
#   docker build -f deploy/docker/camera.Dockerfile -t handover/camera .
# Build context: the repository root. Needs the NVIDIA container toolkit on the host
# (compose asks for the GPU with deploy.resources.reservations.devices).
FROM nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04
ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-venv libgl1 libglib2.0-0 libusb-1.0-0 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --create-home --home-dir /var/lib/handover handover \
 && python3 -m venv /opt/handover/venv
ENV PATH=/opt/handover/venv/bin:$PATH
# torch first, the CUDA build from PyTorch's index: pyproject pins torch==2.13.0 exactly, which
# this install then satisfies (PyPI's default build would be another download).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cu128
RUN pip install torch==2.13.0 --index-url ${TORCH_INDEX}
WORKDIR /opt/handover/src
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY deploy ./deploy
# camera = perception + grasping; add realsense for an Intel RealSense camera.
ARG EXTRAS=camera,realsense
RUN pip install ".[${EXTRAS}]"
USER handover
WORKDIR /var/lib/handover
CMD ["handover-perception", "--config", "/etc/handover/perception.toml"]
