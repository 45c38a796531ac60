# The SIL run with PX4: five PX4 SITL instances (PX4's own SIH physics, headless), the EDMPC processes from
# our image, a Zenoh router. Everything but the PX4 containers is the image built from docker/Dockerfile.
#
#   docker compose -f docker/compose.yaml up --build --exit-code-from orchestrator
#
# Vehicle i <-> service px4-i <-> PX4 instance i-1 (MAV_SYS_ID i) <-> MAVLink UDP 14540+i-1 on the plant
# (udpin://0.0.0.0:14540+i-1, the scenario's plant.px4.system_address_base plus i-1). See docker/README.md.
name: edmpc-sil-px4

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
    command: ["orchestrator", "up", "--plant", "px4", "--clock", "realtime", "--connect", "tcp/router:7447", "--run-id", "sil", "--external", "agent:1,agent:2,agent:3,agent:4,agent:5,network:0,plant:0"]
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

  # Backend px4 (from the scenario the orchestrator serves): listens on UDP 14540..14544.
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

  px4-1:
    image: jonasvautherin/px4-gazebo-headless:1.15.4
    entrypoint: ["/bin/bash", "/edmpc/px4-sitl.sh"]
    command: ["0", "plant"]
    volumes:
      - ./px4-sitl.sh:/edmpc/px4-sitl.sh:ro
    depends_on:
      plant:
        condition: service_started

  px4-2:
    image: jonasvautherin/px4-gazebo-headless:1.15.4
    entrypoint: ["/bin/bash", "/edmpc/px4-sitl.sh"]
    command: ["1", "plant"]
    volumes:
      - ./px4-sitl.sh:/edmpc/px4-sitl.sh:ro
    depends_on:
      plant:
        condition: service_started

  px4-3:
    image: jonasvautherin/px4-gazebo-headless:1.15.4
    entrypoint: ["/bin/bash", "/edmpc/px4-sitl.sh"]
    command: ["2", "plant"]
    volumes:
      - ./px4-sitl.sh:/edmpc/px4-sitl.sh:ro
    depends_on:
      plant:
        condition: service_started

  px4-4:
    image: jonasvautherin/px4-gazebo-headless:1.15.4
    entrypoint: ["/bin/bash", "/edmpc/px4-sitl.sh"]
    command: ["3", "plant"]
    volumes:
      - ./px4-sitl.sh:/edmpc/px4-sitl.sh:ro
    depends_on:
      plant:
        condition: service_started

  px4-5:
    image: jonasvautherin/px4-gazebo-headless:1.15.4
    entrypoint: ["/bin/bash", "/edmpc/px4-sitl.sh"]
    command: ["4", "plant"]
    volumes:
      - ./px4-sitl.sh:/edmpc/px4-sitl.sh:ro
    depends_on:
      plant:
        condition: service_started
