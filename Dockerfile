# admap map-vector service, CPU.
#   docker build -t admap-serve .
#   docker run --rm -p 8000:8000 -v /path/to/model:/models/admap:ro admap-serve
# Bake a model instead (path inside the build context, e.g. models/tiny_fusion):
#   docker build --build-arg MODEL_DIR=models/tiny_fusion -t admap-serve:tiny .
# Settings are ADMAP_* environment variables (serve/settings.py), e.g. -e ADMAP_API_TOKEN=...
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1

WORKDIR /opt/admap

# the exact versions of constraints.txt (shared with scripts/install.sh and CI); torch first and
# alone, the CPU build: nothing after it may pull another torch
COPY constraints.txt ./
RUN python -m pip install -c constraints.txt torch --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml ./
COPY admap ./admap
COPY export ./export
COPY serve ./serve
RUN python -m pip install -c constraints.txt ".[serve]" \
 && python -c "import torch; assert torch.version.cuda is None, torch.__version__"

RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin admap

ARG MODEL_DIR=serve/model_placeholder
COPY --chown=root:root ${MODEL_DIR} /models/admap/

USER admap
ENV ADMAP_MODEL_DIR=/models/admap \
    ADMAP_HOST=0.0.0.0 \
    ADMAP_PORT=8000 \
    ADMAP_BACKEND=ort
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=120s --retries=3 CMD ["python", "-m", "serve.healthcheck"]
CMD ["python", "-m", "serve"]
