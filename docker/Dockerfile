# CPU image: the service with the shipped checkpoints (inside the package) on port 8000, as a
# non-root user, healthy once /ready answers 200 (models loaded and warm).
#   docker build -f docker/Dockerfile -t flowmp:cpu .
#   (--build-arg TORCH_INDEX_URL=<PyTorch's CPU wheel index> keeps the image small: the
#    default index's torch wheel carries the CUDA libraries)
# Versions: the base image by tag, torch here, everything else by docker/constraints.txt.
ARG PYTHON_IMAGE=python:3.11.7-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ARG TORCH_INDEX_URL=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/flowmp && /opt/flowmp/bin/pip install pip==24.3.1
RUN /opt/flowmp/bin/pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.13.0
WORKDIR /src
COPY docker/constraints.txt ./docker/constraints.txt
COPY pyproject.toml README.md ./
COPY models ./models
COPY service ./service
COPY bench/*.py ./bench/
COPY clients ./clients
RUN /opt/flowmp/bin/pip install -c docker/constraints.txt . ./clients

FROM ${PYTHON_IMAGE}
ENV PATH=/opt/flowmp/bin:$PATH PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 \
    FLOWMP_HOST=0.0.0.0 FLOWMP_PORT=8000 FLOWMP_DEVICE=cpu FLOWMP_LOG_FORMAT=json
COPY --from=build /opt/flowmp /opt/flowmp
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin flowmp
USER flowmp
WORKDIR /tmp
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/ready', timeout=2)"]
# FLOWMP_* above (host, port, device, ...): every setting can be changed with -e
CMD ["flowmp", "serve"]
