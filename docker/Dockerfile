# syntax=docker/dockerfile:1
# The LCD descriptor service: `lcd serve` (REST :8000, gRPC :50051) on the bundled model.
#
#   docker compose -f docker/compose.yaml up --build     # from the repository root
#   docker build -f docker/Dockerfile -t lcd-service .   # the build context is the repository root
#
# Two stages: the builder turns the source into a wheel and installs it with the
# `server` extra into a virtualenv; the runtime image gets that virtualenv (no torch,
# no compilers, no pip cache) and the model bundles. Defaults resolve against WORKDIR:
# the model at /app/models/lcd-d256, the data folder at /app/lcd-data.
#
# BASE is the image both stages start from: any Debian-like image whose `python` is
# CPython 3.11 with venv and apt-get (deploy/offline-images.sh passes one it built
# with no registry; see docs/guides/deploy.md).

ARG PYTHON_VERSION=3.11
ARG BASE=python:${PYTHON_VERSION}-slim

FROM ${BASE} AS builder
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# every folder the package-dir mapping names must exist to build the wheel
# (lcd.training's sources ship, torch does not: only the `server` extra is installed)
COPY pyproject.toml README.md ./
COPY lcd lcd
COPY server server
COPY clients clients
COPY proto proto
COPY training training
COPY evaluation evaluation
RUN python -m venv /opt/venv \
 && /opt/venv/bin/pip install --upgrade pip wheel \
 && /opt/venv/bin/pip wheel --no-deps --wheel-dir /wheels . \
 && wheel="$(ls /wheels/lcd_service-*.whl)" \
 && /opt/venv/bin/pip install "${wheel}[server]" \
 # fail the build if anything pulled torch in
 && /opt/venv/bin/python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)" \
 # the service needs neither the installers nor the dependencies' own test suites (about 80 MB)
 && /opt/venv/bin/python -m pip uninstall -q -y pip setuptools wheel \
 && find /opt/venv -depth -type d -name tests -path '*/site-packages/*' -exec rm -rf {} + \
 # nor what no module of the service loads (docker/check_image.py, run below, proves the rest imports and runs):
 # onnxruntime's C-API library, which its Python binding does not link (35 MB), and its transformer tools;
 # the SciPy subpackages nothing imports (statistics, file formats, signal processing, ...: 27 MB; the service
 # uses its k-d tree, interpolation, filters and, through them, linalg, sparse, special, optimize, fft)
 && site="$(/opt/venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" \
 && rm -f "$site"/onnxruntime/capi/libonnxruntime.so.* \
 && rm -rf "$site"/onnxruntime/transformers "$site"/onnxruntime/datasets \
 && (cd "$site/scipy" && rm -rf stats io signal integrate odr misc datasets fftpack differentiate cluster) \
 # numpy's and SciPy's wheels carry byte-identical copies of libgfortran / libquadmath: one file, two names
 && for lib in "$site"/scipy.libs/*; do \
        twin="$site/numpy.libs/$(basename "$lib")"; \
        if cmp -s "$lib" "$twin"; then ln -f "$twin" "$lib"; fi; \
    done

FROM ${BASE} AS runtime
# libgomp: OpenMP runtime of faiss-cpu and onnxruntime wheels
RUN apt-get update \
 && apt-get install --no-install-recommends -y libgomp1 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 10001 --user-group lcd
COPY --from=builder /opt/venv /opt/venv
WORKDIR /app
COPY models models
# the data folder belongs to the service user; a fresh named volume copies this ownership
RUN mkdir -p /app/lcd-data && chown lcd:lcd /app/lcd-data
VOLUME ["/app/lcd-data"]
ENV PATH="/opt/venv/bin:${PATH}" \
    PYTHONUNBUFFERED=1 \
    LCD_HOST=0.0.0.0
USER lcd
# every module of the service imports and every bundled graph runs after the removals above
COPY docker/check_image.py /app/check_image.py
RUN python /app/check_image.py /app/models
EXPOSE 8000 50051
# ready = models loaded and warmed up; urllib raises on 503, so no curl is needed
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('LCD_PORT', '8000'), timeout=2)"]
# SIGTERM (docker stop) drains in-flight work before exit
STOPSIGNAL SIGTERM
CMD ["lcd", "serve", "--host", "0.0.0.0"]
