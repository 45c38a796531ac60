# The testbed's one image: every process of a run (router, orchestrator, network, plant, agents) is
# `docker run IMAGE <module> <args>`, i.e. `python -m <module> <args>`.
# Build from the repository root: docker build -f docker/Dockerfile -t edmpc-sil .
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

WORKDIR /app

# Only what the package needs (pyproject's packages plus their data files); runs/, tests and .git stay out.
COPY pyproject.toml README.md ./
COPY agents ./agents
COPY network ./network
COPY plant ./plant
COPY orchestrator ./orchestrator
RUN pip install . && rm -rf build ./*.egg-info

# Run folders go to /app/runs (mount a volume there to keep them).
ENTRYPOINT ["python", "-m"]
CMD ["orchestrator", "--help"]
