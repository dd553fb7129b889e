# The stand-in for python:3.11-slim that docker/Dockerfile builds on when no registry is reachable
# (deploy/offline-images.sh passes it as BASE): Debian bookworm's CPython 3.11 with venv, as `python`.
ARG BASE=localhost/lcd-offline/debian:bookworm-r1
FROM ${BASE}
ARG DEBIAN_FRONTEND=noninteractive
# ca-certificates: python:3.11-slim has them, so TLS to PostgreSQL or object storage behaves the same
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv python-is-python3 ca-certificates \
 && rm -rf /var/lib/apt/lists/*
CMD ["python"]
