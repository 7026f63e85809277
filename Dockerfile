# One image for every der service; compose.yaml picks the role by command.
#   docker compose build                       python:3.11-slim, torch's CPU index and PyPI (a user's machine)
# Offline (no registry, as tests/container/ builds it): a local base that has python3 and python3-venv,
# and a wheelhouse inside the build context made on the host with
#   pip download -d wheelhouse torch==2.13.0 . setuptools wheel
#   docker build --build-arg BASE=der-base:bookworm --build-arg WHEELHOUSE=wheelhouse \
#     --build-arg TORCH_PIP_ARGS="--no-index --find-links /wheels" \
#     --build-arg PIP_ARGS="--no-index --find-links /wheels" -t der:latest .
ARG BASE=python:3.11-slim
FROM ${BASE}
# torch's CPU wheels by default: PyPI's torch is a multi-GB CUDA build.
ARG TORCH_PIP_ARGS="--index-url https://download.pytorch.org/whl/cpu"
ARG PIP_ARGS=""
ARG WHEELHOUSE=docker/no-wheels
WORKDIR /app
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH
# A venv on every base: Debian's own python refuses system-wide pip installs (PEP 668).
RUN python3 -m venv /opt/venv
COPY ${WHEELHOUSE} /wheels
RUN pip install $TORCH_PIP_ARGS torch==2.13.0
COPY pyproject.toml README.md ./
COPY der ./der
COPY shared ./shared
COPY services ./services
COPY configs ./configs
COPY demos ./demos
RUN pip install $PIP_ARGS . && rm -rf /wheels
# Fill numba's on-disk cache of the replay shard's compiled paths now, so no container compiles at start.
RUN python -c "from services.replay.buffer import warm_up; print(f'replay paths compiled in {warm_up():.1f} s')"
# Unprivileged runtime user. The mount points of compose.yaml's volumes are made here, owned by it, so each
# named volume starts out writable by it: runs/ (state, checkpoints, results), certs/ (the one role's
# certificate a service container mounts, read-only) and /certs/* (the certs step's CA and role folders).
RUN useradd --create-home der \
 && mkdir -p /app/runs /app/certs /certs/ca /certs/actor /certs/replay /certs/pool /certs/learner \
 && chown der /app/runs /app/certs /certs/ca /certs/actor /certs/replay /certs/pool /certs/learner
USER der
CMD ["der", "--help"]
