# syntax=docker/dockerfile:1
# The localisation service on CPU. Build:  docker build -t rpr .
# Run:  rpr-index build MAP --out indexes/map && docker run -p 8000:8000 -v "$PWD/indexes:/data/indexes:ro" rpr
# (or docker compose -f docker/compose.yaml up, which builds the index first)
# The volume is the folder *above* the index: a build swaps the index folder in by rename,
# which a mount point cannot be, and keeps its staging folder and writer lock beside it; an
# admin reload also needs to see the new folder, not the old one a direct mount would pin.
#
# Build arguments (the defaults need nothing but Docker and the internet):
#   BASE_IMAGE       any Debian-based image; one without Python gets Debian's python3 (3.11 on
#                    bookworm), e.g. a debootstrapped base (tests/image does this with podman)
#   RPR_EXTRAS       "" installs what serving and index building need; "sim,train" adds the rest
#   TORCH_INDEX_URL  where torch's CPU build comes from, unless docker/wheels/ holds a
#                    torch-2.13.0+cpu wheel (offline builds; the folder is bind-mounted, not copied)
# Behind a TLS-inspecting proxy, pass its CA bundle to pip (not kept in the image):
#   --secret id=ca-bundle,src=/etc/ssl/certs/ca-certificates.crt
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG RPR_EXTRAS=
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV RPR_INDEX_DIR=/data/indexes/map RPR_MAP_DIR=/data/map RPR_HOST=0.0.0.0 RPR_PORT=8000 \
    PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/rpr PATH=/opt/rpr/bin:$PATH NUMBA_CACHE_DIR=/opt/rpr/numba-cache

# A virtual environment in both cases: Debian's own python3 refuses system-wide pip installs.
RUN if ! python3 -c 'import ensurepip, venv' 2>/dev/null; then \
        apt-get update && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
        && rm -rf /var/lib/apt/lists/*; \
    fi \
    && python3 -m venv /opt/rpr \
    && python -c 'import sys; assert sys.version_info >= (3, 11), f"rpr needs Python >= 3.11, the base has {sys.version}"'

# torch's CPU build first, so that nothing later pulls the CUDA build (several GB).
RUN --mount=type=bind,source=docker/wheels,target=/tmp/wheels \
    --mount=type=secret,id=ca-bundle \
    set -e; \
    if [ -s /run/secrets/ca-bundle ]; then export PIP_CERT=/run/secrets/ca-bundle; fi; \
    if ls /tmp/wheels/torch-2.13.0+cpu-*.whl >/dev/null 2>&1; then \
        pip install --find-links /tmp/wheels torch==2.13.0+cpu; \
    else \
        pip install --index-url "$TORCH_INDEX_URL" torch==2.13.0; \
    fi; \
    python -c 'import torch; assert torch.version.cuda is None, f"expected the CPU build of torch, found CUDA {torch.version.cuda}"'

# The dependencies, from pyproject.toml alone: a change to the code does not reinstall them.
COPY pyproject.toml docker/requirements.py /tmp/rpr-build/
RUN --mount=type=secret,id=ca-bundle \
    set -e; \
    if [ -s /run/secrets/ca-bundle ]; then export PIP_CERT=/run/secrets/ca-bundle; fi; \
    python /tmp/rpr-build/requirements.py /tmp/rpr-build/pyproject.toml "$RPR_EXTRAS" > /tmp/rpr-build/requirements.txt; \
    pip install -r /tmp/rpr-build/requirements.txt

WORKDIR /app
COPY pyproject.toml README.md ./
COPY model ./model
COPY registration ./registration
COPY datasets ./datasets
COPY sim ./sim
COPY training ./training
COPY index ./index
COPY service ./service
RUN --mount=type=secret,id=ca-bundle \
    set -e; \
    if [ -s /run/secrets/ca-bundle ]; then export PIP_CERT=/run/secrets/ca-bundle; fi; \
    pip install --no-deps . && pip check && python -m service.cli --version \
    && rm -rf build ./*.egg-info
# numba's compiled kernels, made now: the code is read-only for the service's user, and a first
# request that compiles them waits ~30 s (docker/compile_kernels.py). From /app, as the service runs.
COPY docker/compile_kernels.py /tmp/rpr-build/
RUN PYTHONPATH=/app python /tmp/rpr-build/compile_kernels.py

COPY docker/entrypoint.sh /usr/local/bin/rpr-entrypoint
RUN chmod 0755 /usr/local/bin/rpr-entrypoint \
    && useradd --create-home --uid 10001 rpr && mkdir -p /data/indexes /data/map && chown -R rpr /data "$NUMBA_CACHE_DIR"
USER rpr

VOLUME ["/data/indexes"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=3s --start-period=60s --retries=3 \
  CMD python -c "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ.get(\"RPR_PORT\", \"8000\")}/ready', timeout=2)"

ENTRYPOINT ["rpr-entrypoint"]
CMD ["serve"]
