# UniTT-Stereo service, CPU image: HTTP API + Gradio UI (/ui) + page (/) on port 7860,
# serving the embedded default model. Jobs, job checkpoints and datasets live in /data.
#   docker build -t unitt-stereo .
#   docker run -p 7860:7860 -v unitt-data:/data -e UNITT_API_TOKEN=secret unitt-stereo
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    GRADIO_ANALYTICS_ENABLED=False

# jemalloc for the server (LD_PRELOAD below): it keeps freed activations for reuse, where
# glibc unmaps them and faults them in again on every forward (about 110,000 page faults per
# pair of ViT-B tiles). A ViT-B bf16 tile ran about 6% faster with it here.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libjemalloc2 \
    && rm -rf /var/lib/apt/lists/* \
    && ln -s "$(dpkg -L libjemalloc2 | grep '/libjemalloc.so.2$')" /usr/local/lib/libjemalloc.so.2

# torch first, as CPU wheels from the PyTorch index, so the project's `torch` requirement
# is already met and no CUDA wheels are pulled in.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /app
COPY pyproject.toml README.md ./
COPY model ./model
COPY app ./app
COPY static ./static
# The project, then a check that the embedded default model is inside the image and loads.
RUN pip install . \
    && python -c "from model import load_model; load_model(None)"

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin unitt \
    && mkdir -p /data/jobs /data/checkpoints /data/datasets \
    && chown -R unitt:unitt /data
USER unitt

# Freed memory is kept (no decay): resident memory stays at the high-water mark.
ENV LD_PRELOAD=/usr/local/lib/libjemalloc.so.2 \
    MALLOC_CONF=background_thread:false,dirty_decay_ms:-1,muzzy_decay_ms:-1,oversize_threshold:0

ENV UNITT_HOST=0.0.0.0 \
    UNITT_PORT=7860 \
    UNITT_DEVICE=cpu \
    UNITT_JOBS_DIR=/data/jobs \
    UNITT_CHECKPOINTS_DIR=/data/checkpoints \
    UNITT_DATA_ROOT=/data/datasets \
    UNITT_STATIC_DIR=/app/static
VOLUME ["/data"]
EXPOSE 7860

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:7860/healthz', timeout=4)"]

CMD ["unitt", "serve"]
