# The images of compose.replicas.yaml built here with no container registry, by
# deploy/offline-images.sh (podman; Debian packages and PyPI only), then from the repository root:
#
#   podman-compose -f deploy/compose.replicas.yaml -f deploy/compose.offline.yaml up -d
#
# An override that only swaps image names and build arguments: everything else (environment,
# volumes, health checks, ports, nginx.conf) is compose.replicas.yaml's.
services:
  postgres:
    image: localhost/lcd-offline/postgres:15     # Debian's postgresql-15 (deploy/offline/postgres.Containerfile)

  lcd-a:
    build:
      args:
        BASE: localhost/lcd-offline/python:3.11  # Debian's python3 (deploy/offline/python.Containerfile)

  lcd-b:
    build:
      args:
        BASE: localhost/lcd-offline/python:3.11

  lb:
    image: localhost/lcd-offline/nginx:bookworm  # Debian's nginx 1.22 (deploy/offline/nginx.Containerfile)
