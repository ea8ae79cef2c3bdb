# The three machines as containers: one compose profile per machine.
#   camera machine:   docker compose -f deploy/docker-compose.yml --profile camera up -d
#   planning machine: docker compose -f deploy/docker-compose.yml --profile planning up -d
#   realtime machine: docker compose -f deploy/docker-compose.yml --profile realtime up -d
# Each machine first gets /etc/handover (deploy/README.md, "Three machines"): zenoh/ with that
# machine's router and client configs, certs/ with that machine's keys, and the service TOMLs.
# Host networking: the router listens on the machine's own address (port 7447) and the services
# reach it on localhost, as with systemd. Stopping sends SIGINT, on which every service stops
# cleanly (control brings the arm to rest first).
name: handover

services:
  router-camera:
    profiles: ["camera"]
    build:
      context: ..
      dockerfile: deploy/docker/Dockerfile
      target: router
    image: handover/router
    command: ["--config", "/etc/handover/zenoh/router.json5"]
    network_mode: host
    restart: on-failure
    stop_signal: SIGINT
    volumes:
      - /etc/handover:/etc/handover:ro

  perception:
    profiles: ["camera"]
    build:
      context: ..
      dockerfile: deploy/docker/camera.Dockerfile
    image: handover/camera
    command: ["handover-perception", "--config", "/etc/handover/perception.toml"]
    depends_on: ["router-camera"]
    network_mode: host
    restart: on-failure
    stop_signal: SIGINT
    volumes:
      - /etc/handover:/etc/handover:ro
    # the RGB-D camera on USB
    devices:
      - /dev/bus/usb:/dev/bus/usb
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: ["gpu"]

  grasping:
    profiles: ["camera"]
    image: handover/camera
    command: ["handover-grasping", "--config", "/etc/handover/grasping.toml"]
    depends_on: ["router-camera", "perception"]
    network_mode: host
    restart: on-failure
    stop_signal: SIGINT
    volumes:
      - /etc/handover:/etc/handover:ro
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: ["gpu"]

  router-planning:
    profiles: ["planning"]
    image: handover/router
    build:
      context: ..
      dockerfile: deploy/docker/Dockerfile
      target: router
    command: ["--config", "/etc/handover/zenoh/router.json5"]
    network_mode: host
    restart: on-failure
    stop_signal: SIGINT
    volumes:
      - /etc/handover:/etc/handover:ro

  planner:
    profiles: ["planning"]
    build:
      context: ..
      dockerfile: deploy/docker/Dockerfile
      target: planning
    image: handover/planning
    command: ["handover-planner", "--config", "/etc/handover/planner.toml"]
    depends_on: ["router-planning"]
    network_mode: host
    restart: on-failure
    stop_signal: SIGINT
    volumes:
      - /etc/handover:/etc/handover:ro

  recorder:
    profiles: ["planning"]
    image: handover/planning
    # a new file per start ($$ is compose's escaped $): a killed recorder leaves its file readable
    command: ["sh", "-c", "exec handover-recorder --zenoh-config /etc/handover/zenoh/recorder.json5 --cell cell0 -o /var/lib/handover/recordings/$$(date +%Y%m%d-%H%M%S).mcap"]
    depends_on: ["router-planning"]
    network_mode: host
    restart: on-failure
    stop_signal: SIGINT
    volumes:
      - /etc/handover:/etc/handover:ro
      - /var/lib/handover/recordings:/var/lib/handover/recordings

  router-realtime:
    profiles: ["realtime"]
    image: handover/router
    build:
      context: ..
      dockerfile: deploy/docker/Dockerfile
      target: router
    command: ["--config", "/etc/handover/zenoh/router.json5"]
    network_mode: host
    restart: on-failure
    stop_signal: SIGINT
    volumes:
      - /etc/handover:/etc/handover:ro

  control:
    profiles: ["realtime"]
    build:
      context: ..
      dockerfile: deploy/docker/Dockerfile
      target: realtime
      args:
        EXTRAS: "realtime,franka"
    image: handover/realtime
    # chrt: SCHED_FIFO 80 for control, as the systemd unit's CPUSchedulingPolicy=fifo
    command: ["chrt", "--fifo", "80", "handover-control", "--config", "/etc/handover/control.toml"]
    depends_on: ["router-realtime"]
    network_mode: host
    restart: on-failure
    stop_signal: SIGINT
    volumes:
      - /etc/handover:/etc/handover:ro
    # isolated cores, the right to SCHED_FIFO, locked memory
    cpuset: "2,3"
    cap_add: ["SYS_NICE", "IPC_LOCK"]
    ulimits:
      rtprio: 95
      memlock: -1
