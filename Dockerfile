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
