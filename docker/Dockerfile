# One image per service, from one file: `docker build -f docker/Dockerfile --target planner .`
# Dependencies are installed before the source is copied, so editing code rebuilds fast.
ARG PYTHON_VERSION=3.11
FROM python:${PYTHON_VERSION}-slim AS base
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/*
RUN useradd --create-home --uid 10001 lensdff
WORKDIR /app
# torch first, pinned: the CPU build by default (give PIP_EXTRA_INDEX_URL for another).
ARG TORCH_SPEC=torch==2.13.0
RUN pip install --no-cache-dir "${TORCH_SPEC}"
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml','rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install --no-cache-dir -r /tmp/requirements.txt
COPY shared ./shared
COPY services ./services
RUN pip install --no-cache-dir --no-deps . && rm -rf /app/build
USER lensdff
ENV LENSDFF_ZENOH_MODE=client \
    LENSDFF_ZENOH_CONNECT=tcp/zenoh:7447 \
    LENSDFF_HOME=/data \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1

FROM base AS perception
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s CMD ["lensdff", "health", "perception", "--timeout-s", "3"]
ENTRYPOINT ["lensdff-perception"]

FROM base AS distill
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s CMD ["lensdff", "health", "distill", "--timeout-s", "3"]
ENTRYPOINT ["lensdff-distill"]

FROM base AS planner
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s CMD ["lensdff", "health", "planner", "--timeout-s", "3"]
ENTRYPOINT ["lensdff-planner"]

FROM base AS evaluator
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s CMD ["lensdff", "health", "evaluator", "--timeout-s", "3"]
ENTRYPOINT ["lensdff-evaluator"]
