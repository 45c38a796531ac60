# The SIL run without PX4: the sim plant in lockstep, every process in its own container, a Zenoh router.
# Needs nothing but Docker; from the repository root:
#
#   docker compose -f docker/compose.sim.yaml up --build --exit-code-from orchestrator
#   docker-compose -f docker/compose.sim.yaml up --build --exit-code-from orchestrator    # Compose 1.29
#
# EDMPC_BASE_IMAGE replaces the image's base (python:3.11-slim), e.g. one made by docker/base-image.sh.
# Scenario options go on the orchestrator's command (--scenario, --duration, --seed, --set ...).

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
    command: ["orchestrator", "up", "--plant", "sim", "--clock", "lockstep", "--connect", "tcp/router:7447", "--run-id", "sil", "--external", "agent:1,agent:2,agent:3,agent:4,agent:5,network:0,plant:0"]
    volumes:
      - ${EDMPC_RUNS:-../runs}:/app/runs
    # --exit-code-from stops every container once one has ended: the orchestrator defers that SIGTERM
    # until its run folder is written, and compose waits this long for it
    stop_grace_period: 60s

  network:
    <<: *process
    command: ["network", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]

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

volumes:
  jit-cache:
