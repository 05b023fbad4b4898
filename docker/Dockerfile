# One image per service, from one file: `docker build -f docker/Dockerfile --target planner .`
# (compose.yaml builds all four). Configuration is by environment variables only (README).
#
# Build arguments:
#   TORCH_VARIANT    cpu (default) or cuda: which torch build the image must contain; the
#                    build fails if the index served the other one.
#   TORCH_INDEX_URL  the wheel index torch==2.13.0 comes from (empty: pip's default index,
#                    which may serve a CUDA build on Linux). Set it to a CPU or a CUDA wheel
#                    index of PyTorch, or a mirror of one (docs/deployment.md).
#
# Layer order keeps rebuilds fast: system packages, torch, the other dependencies (from
# pyproject.toml and the pinned versions of scripts/constraints.txt), and only then the source.
ARG PYTHON_VERSION=3.11
FROM python:${PYTHON_VERSION}-slim AS base
# open3d 0.20 links libGL, libEGL, libX11 (via libgl1), libudev and libusb; torch needs libgomp.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libusb-1.0-0 libgl1 libegl1 libudev1 libgomp1 \
    && rm -rf /var/lib/apt/lists/*
RUN useradd --create-home --uid 10001 lensdff \
    && mkdir -p /data \
    && chown lensdff:lensdff /data
WORKDIR /app

ARG TORCH_VARIANT=cpu
ARG TORCH_INDEX_URL=
RUN if [ -n "${TORCH_INDEX_URL}" ]; then \
        pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "torch==2.13.0"; \
    else \
        pip install --no-cache-dir "torch==2.13.0"; \
    fi \
    && python -c "import sys, torch; cuda = torch.version.cuda; want = '${TORCH_VARIANT}'; \
ok = (want == 'cpu' and cuda is None) or (want == 'cuda' and cuda is not None); \
print('torch', torch.__version__, 'cuda', cuda); \
sys.exit(0 if ok else f'TORCH_VARIANT={want} but the index served torch {torch.__version__} \
(cuda {cuda}): set TORCH_INDEX_URL to a {want} wheel index')"

COPY pyproject.toml README.md ./
COPY scripts/constraints.txt ./scripts/constraints.txt
COPY docker/requirements.py ./docker/requirements.py
# The dependencies every service shares (pyproject's `dependencies`), at the pinned versions.
RUN python docker/requirements.py > /tmp/requirements.txt \
    && pip install --no-cache-dir -c scripts/constraints.txt -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

# LENSDFF_HOME is the state directory; compose mounts the demo store's named volume there.
ENV LENSDFF_ZENOH_MODE=client \
    LENSDFF_ZENOH_CONNECT=tcp/zenoh:7447 \
    LENSDFF_HOME=/data \
    PYTHONUNBUFFERED=1 \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1

# Each health check asks the service's own `health` verb over Zenoh (`lensdff-health`, which
# needs only the shared layer): it waits up to 5 s for the router, then 3 s for the reply;
# exit 1 when the service does not answer.
FROM base AS perception
# Only this service's extra (pyproject's optional-dependencies), then the source.
RUN python docker/requirements.py perception > /tmp/requirements.txt \
    && pip install --no-cache-dir -c scripts/constraints.txt -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY shared ./shared
COPY app ./app
COPY services ./services
RUN pip install --no-cache-dir --no-deps . && rm -rf /app/build
USER lensdff
HEALTHCHECK --interval=15s --timeout=10s --start-period=120s --retries=3 \
    CMD ["lensdff-health", "perception", "--timeout-s", "3"]
ENTRYPOINT ["lensdff-perception"]

FROM base AS distill
# Only this service's extra (pyproject's optional-dependencies), then the source.
RUN python docker/requirements.py distill > /tmp/requirements.txt \
    && pip install --no-cache-dir -c scripts/constraints.txt -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY shared ./shared
COPY app ./app
COPY services ./services
RUN pip install --no-cache-dir --no-deps . && rm -rf /app/build
USER lensdff
HEALTHCHECK --interval=15s --timeout=10s --start-period=60s --retries=3 \
    CMD ["lensdff-health", "distill", "--timeout-s", "3"]
ENTRYPOINT ["lensdff-distill"]

FROM base AS planner
# Only this service's extra (pyproject's optional-dependencies), then the source.
RUN python docker/requirements.py planner > /tmp/requirements.txt \
    && pip install --no-cache-dir -c scripts/constraints.txt -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY shared ./shared
COPY app ./app
COPY services ./services
RUN pip install --no-cache-dir --no-deps . && rm -rf /app/build
USER lensdff
HEALTHCHECK --interval=15s --timeout=10s --start-period=60s --retries=3 \
    CMD ["lensdff-health", "planner", "--timeout-s", "3"]
ENTRYPOINT ["lensdff-planner"]

FROM base AS evaluator
# Only this service's extra (pyproject's optional-dependencies), then the source.
RUN python docker/requirements.py evaluator > /tmp/requirements.txt \
    && pip install --no-cache-dir -c scripts/constraints.txt -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY shared ./shared
COPY app ./app
COPY services ./services
RUN pip install --no-cache-dir --no-deps . && rm -rf /app/build
USER lensdff
HEALTHCHECK --interval=15s --timeout=10s --start-period=60s --retries=3 \
    CMD ["lensdff-health", "evaluator", "--timeout-s", "3"]
ENTRYPOINT ["lensdff-evaluator"]
