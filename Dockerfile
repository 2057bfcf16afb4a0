# One image for every slr service; docker-compose.yml picks the module each container runs.
#   docker build -t slr .                      (python:3.11-slim, CPU torch from PyTorch's index)
#   docker build --build-arg BASE_IMAGE=... .  (any Debian-like image with python3.11 + venv)
# docker/build/wheels/ may hold wheels pip should prefer (e.g. a local CPU torch) and
# docker/build/ca/*.crt a CA bundle pip should trust; both are empty in git.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
# BUILD_LABEL tags every image of a build, the intermediate ones too, so a test can remove its own
ARG BUILD_LABEL=""
LABEL io.slr.build=${BUILD_LABEL}
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 PIP_DEFAULT_TIMEOUT=120
COPY docker/build/ /build/
# pip-cert.sh: PIP_CERT (pip and its build subprocesses) when docker/build/ca/ holds a bundle
RUN python3 -m venv /opt/venv \
    && printf '%s\n' 'cert=$(ls /build/ca/*.crt 2>/dev/null | head -n1 || true)' \
      '[ -z "$cert" ] || export PIP_CERT="$cert"' > /build/pip-cert.sh
# torch alone first: the CPU build (+cpu sorts above PyPI's CUDA build of the same version)
RUN set -eu; . /build/pip-cert.sh; \
    /opt/venv/bin/pip install --find-links /build/wheels \
      ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} torch==2.13.0 \
    && /opt/venv/bin/python -c "import torch; assert not torch.version.cuda, torch.version.cuda"
COPY pyproject.toml README.md /src/
# the pinned dependencies from pyproject.toml, in their own layer so code changes rebuild fast
RUN set -eu; . /build/pip-cert.sh; \
    /opt/venv/bin/python -c "import tomllib; \
print('\n'.join(tomllib.load(open('/src/pyproject.toml', 'rb'))['project']['dependencies']))" \
      > /build/requirements.txt \
    && /opt/venv/bin/pip install --find-links /build/wheels \
      -r /build/requirements.txt
COPY services /src/services
RUN set -eu; . /build/pip-cert.sh; \
    /opt/venv/bin/pip install --no-deps /src

FROM ${BASE_IMAGE}
ARG BUILD_LABEL=""
LABEL io.slr.build=${BUILD_LABEL}
RUN useradd --create-home --uid 10001 slr \
    && mkdir -p /data /var/cache/slr/numba && chown slr:slr /data /var/cache/slr/numba
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/var/cache/slr/numba \
    SLR_DATA_DIR=/data \
    SLR_API_HOST=0.0.0.0 \
    SLR_ZENOH_LISTEN=tcp/0.0.0.0:7447 \
    SLR_HEALTH_FILE=/tmp/slr.health
USER slr
WORKDIR /home/slr
# compile the numba kernels (the renderer's, the one-hot convolution's, the pooling's) once,
# here, instead of in every process that starts
RUN python -c "from services.simulator.world import compile_kernels; compile_kernels(); \
import services.models.kernels"
VOLUME ["/data"]
EXPOSE 7447 8000
CMD ["slr", "--help"]
