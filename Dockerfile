# The localisation service on CPU. Build:  docker build -t rpr .
# Run:  rpr-index build MAP --out indexes/map && docker run -p 8000:8000 -v "$PWD/indexes:/data/indexes:ro" rpr
# (or docker compose -f docker/compose.yaml up, which builds the index first)
# The volume is the folder *above* the index: a build swaps the index folder in by rename,
# which a mount point cannot be, and keeps its staging folder and writer lock beside it; an
# admin reload also needs to see the new folder, not the old one a direct mount would pin.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    RPR_INDEX_DIR=/data/indexes/map RPR_MAP_DIR=/data/map RPR_HOST=0.0.0.0 RPR_PORT=8000

WORKDIR /app
# CPU-only torch first, from PyTorch's CPU wheel index, so the project install does not pull CUDA.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
COPY pyproject.toml README.md ./
# Only what serving needs: the default install has no simulator (rpr[sim]) and no training (rpr[train]).
COPY model ./model
COPY datasets ./datasets
COPY sim ./sim
COPY training ./training
COPY index ./index
COPY service ./service
RUN pip install . && python -m service.cli --version

COPY docker/entrypoint.sh /usr/local/bin/rpr-entrypoint
RUN useradd --create-home --uid 10001 rpr && mkdir -p /data/indexes /data/map && chown -R rpr /data
USER rpr

VOLUME ["/data/indexes"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
  CMD python -c "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ.get(\"RPR_PORT\", \"8000\")}/ready', timeout=2)"

ENTRYPOINT ["rpr-entrypoint"]
CMD ["serve"]
