# The SIL run without PX4: the sim plant in lockstep, every process in its own container, a Zenoh router.
# Needs nothing but Docker:
#
#   docker compose -f docker/compose.sim.yaml up --build --exit-code-from orchestrator
#
# The same command lines run outside Docker with the router at 127.0.0.1 (tests/test_docker.py does that).
name: edmpc-sil

services:
  # The run's Zenoh router: eclipse-zenoh in router mode, the same build as every client; it ends by
  # itself a moment after the orchestrator has left.
  router:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: edmpc-sil:latest
    command: ["orchestrator.router", "--listen", "tcp/0.0.0.0:7447", "--run", "sil"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1).close()"]
      interval: 1s
      timeout: 2s
      retries: 120

  # Serves every process its slice of the scenario, waits for all of them, records, stops, reports.
  # Run folders: ./runs/<UTC time>-paper-edmpc/ on the host.
  orchestrator:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: edmpc-sil:latest
    command: ["orchestrator", "up", "--plant", "sim", "--clock", "lockstep", "--connect", "tcp/router:7447", "--run-id", "sil", "--external", "agent:1,agent:2,agent:3,agent:4,agent:5,network:0,plant:0"]
    depends_on:
      router:
        condition: service_healthy
    volumes:
      - ../runs:/app/runs

  network:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: edmpc-sil:latest
    command: ["network", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]
    depends_on:
      router:
        condition: service_healthy

  plant:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: edmpc-sil:latest
    command: ["plant", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]
    depends_on:
      router:
        condition: service_healthy

  agent-1:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: edmpc-sil:latest
    command: ["agents", "--id", "1", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]
    depends_on:
      router:
        condition: service_healthy

  agent-2:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: edmpc-sil:latest
    command: ["agents", "--id", "2", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]
    depends_on:
      router:
        condition: service_healthy

  agent-3:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: edmpc-sil:latest
    command: ["agents", "--id", "3", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]
    depends_on:
      router:
        condition: service_healthy

  agent-4:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: edmpc-sil:latest
    command: ["agents", "--id", "4", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]
    depends_on:
      router:
        condition: service_healthy

  agent-5:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: edmpc-sil:latest
    command: ["agents", "--id", "5", "--run", "sil", "--connect", "tcp/router:7447", "--config-timeout", "120"]
    depends_on:
      router:
        condition: service_healthy
