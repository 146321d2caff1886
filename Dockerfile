# The larpose service image: python:3.11-slim, the serve extra only (no torch), non-root.
#   docker build -t larpose .
#   docker run --rm -p 8000:8000 larpose
# The committed bundle (service/default_bundle) is served unless LARPOSE_BUNDLE_DIR points elsewhere
# (mount one with -v /path/to/bundle:/bundle:ro -e LARPOSE_BUNDLE_DIR=/bundle).
# It listens on 0.0.0.0, as a container must for -p to reach it; so /v1/benchmark stays off until
# LARPOSE_BENCHMARK_TOKEN is set. Publish on the host's loopback (-p 127.0.0.1:8000:8000) unless
# other machines should reach it.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    LARPOSE_HOST=0.0.0.0 \
    LARPOSE_PORT=8000

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin larpose
WORKDIR /app

# The README's serve install path: pip install '.[serve]', then larpose serve.
# Only the torch-free core and the service are copied: `larpose` registers the subcommands of the
# packages it finds (larpose.cli), so this image has `larpose serve` and `larpose data` only.
COPY pyproject.toml README.md ./
COPY larpose ./larpose
COPY service ./service
RUN pip install '.[serve]' \
    && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)"

USER larpose
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import os, sys, urllib.request; r = urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('LARPOSE_PORT', '8000'), timeout=4); sys.exit(0 if r.status == 200 else 1)"
CMD ["larpose", "serve"]
