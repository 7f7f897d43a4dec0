# syntax=docker/dockerfile:1
#
# One image for every pbrl process: `coordinator serve`, `worker join` and the `pbrl` CLI, run
# as the unprivileged user pbrl (uid 1000) under tini, which forwards signals to the one process
# and reaps what it leaves behind. Built from the repository root:
#
#   docker build -f deploy/docker/Dockerfile -t pbrl .
#
# torch is installed first, pinned, in a layer of its own: it is most of the image and changes
# least often. The default is the CPU build the Makefile installs. For an NVIDIA GPU image, name a
# CUDA wheel index of PyTorch's (the GPU driver comes from the host; the wheels bring CUDA):
#
#   docker build -f deploy/docker/Dockerfile --build-arg TORCH_INDEX_URL=<PyTorch's cu12x index> -t pbrl:cuda .
FROM python:3.11-slim-bookworm

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=

RUN apt-get update \
    && apt-get install -y --no-install-recommends tini \
    && rm -rf /var/lib/apt/lists/*

RUN groupadd --gid 1000 pbrl \
    && useradd --uid 1000 --gid pbrl --create-home --shell /usr/sbin/nologin pbrl

ENV PATH=/opt/pbrl/bin:$PATH \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1
RUN python -m venv /opt/pbrl

RUN pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} "torch==${TORCH_VERSION}"

# The project, and the PostgreSQL driver for `coordinator serve --db postgresql+psycopg://...`.
COPY pyproject.toml README.md /src/
COPY coordinator /src/coordinator
COPY envs /src/envs
COPY policies /src/policies
COPY worker /src/worker
RUN pip install "/src[postgres]" && rm -rf /src

# Where compose and Kubernetes mount the coordinator's state, the keys and the worker's cache;
# owned by pbrl so that a fresh Docker volume mounted there is too.
RUN install -d -o pbrl -g pbrl /var/lib/pbrl /var/cache/pbrl \
    && install -d -m 0700 -o pbrl -g pbrl /etc/pbrl/keys /etc/pbrl/worker-keys

USER pbrl
WORKDIR /var/lib/pbrl
ENV PBRL_CACHE=/var/cache/pbrl
EXPOSE 5555
ENTRYPOINT ["tini", "--"]
CMD ["pbrl", "--help"]
