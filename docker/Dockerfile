# The testbed's one image: every process of a run (router, orchestrator, network, plant, agents, the PX4
# launcher) is `docker run IMAGE <module> <args>`, i.e. `python -m <module> <args>`.
#
#   docker build -f docker/Dockerfile -t edmpc-sil .                        # from the repository root
#   docker build -f docker/Dockerfile --build-arg BASE_IMAGE=edmpc-base:bookworm -t edmpc-sil .
#
# BASE_IMAGE: a Debian-like image with python3 (>= 3.11) and its venv module; python:3.11-slim by default,
# a local one where no registry can be pulled from (docker/base-image.sh makes one from Debian's packages).
# Python packages: from docker/wheelhouse/ when it holds wheels (docker/wheelhouse.sh fills it on the host:
# an offline build with the host's exact versions), else from PyPI.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS base
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    PATH=/opt/edmpc/bin:$PATH
# gcc compiles the MPC's solver once per OCP (agents/sqp.py, `sqp-native`; the Jacobian of the others, `jit`):
# without it the agents solve with sqp-hpipm, slower and not bit for bit like a host run that has a compiler.
# The solver links casadi's own hpipm: the Haswell build (`python -m orchestrator hpipm --install`, agents/hpipm.py)
# is not installed in the image, so a container's run equals a host run with ocp.solver.hpipm = "wheel".
RUN if ! command -v gcc >/dev/null; then \
        apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev && rm -rf /var/lib/apt/lists/*; \
    fi

# The package and its dependencies in a virtual environment; the wheels and the sources stay in this stage.
FROM base AS install
COPY docker/wheelhouse /tmp/wheelhouse
# Only what the package needs (pyproject's packages plus their data files); runs/, tests and .git stay out.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY common ./common
COPY agents ./agents
COPY controllers ./controllers
COPY network ./network
COPY plant ./plant
COPY orchestrator ./orchestrator
RUN python3 -m venv /opt/edmpc \
    && if ls /tmp/wheelhouse/*.whl >/dev/null 2>&1; then offline="--no-index --find-links /tmp/wheelhouse"; fi \
    && pip install $offline .

FROM base
COPY --from=install /opt/edmpc /opt/edmpc
# The paper scenario's compiled solver, so that the first run does not compile it while PX4 boots; a new
# jit-cache volume starts as a copy of this folder.
RUN python -c "from orchestrator.scenarios import load_scenario, resolve; from agents.ocp import LocalOcp; \
a = resolve(load_scenario('paper')).agents[0]; LocalOcp(a.ocp, a.airframe, a.dt_s, a.rk4_substeps)"
# Run folders go to /app/runs (mount a volume there to keep them).
WORKDIR /app
ENTRYPOINT ["python", "-m"]
CMD ["orchestrator", "--help"]
