# One image for every der service; compose.yaml picks the role by command.
FROM python:3.11-slim
WORKDIR /app
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
# torch's CPU wheels: the default index would pull a multi-GB CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY der ./der
COPY shared ./shared
COPY services ./services
COPY configs ./configs
COPY demos ./demos
RUN pip install .
# Fill numba's on-disk cache of the replay shard's compiled paths now, so no container compiles at start.
RUN python -c "from services.replay.buffer import warm_up; print(f'replay paths compiled in {warm_up():.1f} s')"
# Unprivileged runtime user; runs/ is where the learner writes.
RUN useradd --create-home der && mkdir -p /app/runs && chown der /app/runs
USER der
CMD ["der", "--help"]
