# Images of the planning and realtime machines and of the router (CPU only).
#   docker build -f deploy/docker/Dockerfile --target planning -t handover/planning .
# Build context: the repository root. Targets: router, planning, realtime, sim.
# Certificates and configs are never baked in: compose mounts /etc/handover read-only.
FROM python:3.12-slim AS base
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN useradd --system --create-home --home-dir /var/lib/handover handover \
 && python -m venv /opt/handover/venv
ENV PATH=/opt/handover/venv/bin:$PATH
WORKDIR /opt/handover/src
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY deploy ./deploy

# The router: the package's base dependencies carry eclipse-zenoh; `handover router`.
FROM base AS router
RUN pip install .
USER handover
WORKDIR /var/lib/handover
EXPOSE 7447
ENTRYPOINT ["handover", "router"]
CMD ["--config", "/etc/handover/zenoh/router.json5"]

FROM base AS planning
RUN pip install ".[planning]"
USER handover
WORKDIR /var/lib/handover
CMD ["handover-planner", "--config", "/etc/handover/planner.toml"]

# Control and, for a real robot, its driver: EXTRAS=realtime,franka for a Panda (panda-python),
# realtime,fr3 for an FR3 (pylibfranka).
FROM base AS realtime
ARG EXTRAS=realtime
RUN pip install ".[${EXTRAS}]"
USER handover
WORKDIR /var/lib/handover
CMD ["handover-control", "--config", "/etc/handover/control.toml"]

# The MuJoCo stand-in world (camera, person, robot) for a three-machine rehearsal without hardware.
FROM base AS sim
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/* \
 && pip install ".[sim]"
ENV MUJOCO_GL=egl LP_NUM_THREADS=1
USER handover
WORKDIR /var/lib/handover
CMD ["handover-sim", "--zenoh-config", "/etc/handover/zenoh/sim.json5"]
