# The SIL run with PX4: five PX4 SITL instances (headless, the plant as their simulator: the hil plant, in
# lockstep), the EDMPC processes, a Zenoh router, all from the one image of docker/Dockerfile; PX4 itself comes
# from a PX4 SITL build folder (bin/px4, etc/), mounted read-only: EDMPC_PX4_SITL, default ../shared/px4-sitl
# beside the repository, where this project's own machines keep it (docs/px4.md: how to make one).
#
#   EDMPC_PX4_SITL=/path/to/px4-sitl docker compose -f docker/compose.yaml up --build --exit-code-from orchestrator
#
# Vehicle i <-> service px4-i <-> PX4 instance i-1 (MAV_SYS_ID i) <-> its simulator link, TCP 4560+i-1 on the
# plant, and MAVLink UDP 14540+i-1 on the plant (udpin://0.0.0.0:14540+i-1, the scenario's
# plant.px4.system_address_base plus i-1). See docker/README.md.

# What every service shares (YAML anchors, merged with <<: one block per kind of process, not per process).
# Every process runs from the one image.
x-image: &image
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      BASE_IMAGE: ${EDMPC_BASE_IMAGE:-python:3.11-slim}
  image: edmpc-sil:latest
  # OpenBLAS's kernels as the host's, where the host names them (set there, passed on; unset, left unset): with
  # another kernel numpy's products round differently, the Riccati terminal weight P_f differs in its last bits,
  # and so does every figure of the run (CI's machine of 2026-12-24 had OPENBLAS_CORETYPE=Haswell on an AVX-512
  # CPU: the container's OpenBLAS, choosing SkylakeX, made P_f[0, 0] 527.964974918933 against 527.9649749189329)
  environment:
    - OPENBLAS_CORETYPE

# A process of the run: it joins the router once the router answers, and asks the orchestrator for its slice.
x-process: &process
  <<: *image
  depends_on:
    router:
      condition: service_healthy

# An agent: the agents share the compiled MPC Jacobians (the jit-cache volume).
x-agent: &agent
  <<: *process
  volumes:
    - jit-cache:/root/.cache/edmpc-sil

# Vehicle i's PX4 SITL, instance i - 1, from the PX4 build folder mounted read-only; started by
# `python -m orchestrator.px4_sitl` with the parameters of the run's plant slice, in the plant's network (so it
# connects to its simulator, the plant, on 127.0.0.1 as outside Docker).
x-px4: &px4
  <<: *image
  network_mode: service:plant
  depends_on:
    plant:
      condition: service_started
  volumes:
    - ${EDMPC_PX4_SITL:-../../shared/px4-sitl}:/opt/px4-sitl:ro

services:
  # The run's Zenoh router: eclipse-zenoh in router mode, the same build as every client; it ends by
  # itself a moment after the orchestrator has left.
  router:
    <<: *image
    command: ["orchestrator.router", "--listen", "tcp/0.0.0.0:7447", "--run", "sil"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1).close()"]
      interval: 1s
      timeout: 2s
      retries: 120

  # Serves every process its slice of the scenario, waits for all of them, records, stops, reports.
  # Run folders: runs/<UTC time>-paper-edmpc/ in the repository (the ../runs volume).
  orchestrator:
    <<: *process
    # lockstep with PX4 inside: the autopilots' clock is the plant's, so the run is the same on any machine
    command: ["orchestrator", "up", "--plant", "px4", "--clock", "lockstep", "--connect", "tcp/router:7447", "--run-id", "sil", "--external", "agent:1,agent:2,agent:3,agent:4,agent:5,network:0,plant:0"]
    volumes:
      - ${EDMPC_RUNS:-../runs}:/app/runs
    # --exit-code-from stops every container once one has ended: the orchestrator defers that SIGTERM
    # until its run folder is written, and compose waits this long for it
    stop_grace_period: 60s

  network:
    <<: *process
    command: ["network", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]

  # Backend px4 (from the scenario the orchestrator serves): PX4's simulator on TCP 4560..4564, MAVSDK on UDP
  # 14540..14544; the px4-i containers share this container's network, so PX4 reaches it on 127.0.0.1.
  plant:
    <<: *process
    command: ["plant", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]

  agent-1:
    <<: *agent
    command: ["agents", "--id", "1", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]

  agent-2:
    <<: *agent
    command: ["agents", "--id", "2", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]

  agent-3:
    <<: *agent
    command: ["agents", "--id", "3", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]

  agent-4:
    <<: *agent
    command: ["agents", "--id", "4", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]

  agent-5:
    <<: *agent
    command: ["agents", "--id", "5", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]

  px4-1:
    <<: *px4
    command: ["orchestrator.px4_sitl", "--id", "1", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120", "--sitl", "/opt/px4-sitl"]

  px4-2:
    <<: *px4
    command: ["orchestrator.px4_sitl", "--id", "2", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120", "--sitl", "/opt/px4-sitl"]

  px4-3:
    <<: *px4
    command: ["orchestrator.px4_sitl", "--id", "3", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120", "--sitl", "/opt/px4-sitl"]

  px4-4:
    <<: *px4
    command: ["orchestrator.px4_sitl", "--id", "4", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120", "--sitl", "/opt/px4-sitl"]

  px4-5:
    <<: *px4
    command: ["orchestrator.px4_sitl", "--id", "5", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120", "--sitl", "/opt/px4-sitl"]

volumes:
  jit-cache:
