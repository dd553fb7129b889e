# The stand-in for nginx:1.27-alpine in deploy/compose.replicas.yaml when no registry is reachable
# (deploy/offline-images.sh): Debian bookworm's nginx (1.22, with the http2 and grpc modules
# deploy/nginx.conf uses), which the compose file mounts its nginx.conf into.
ARG BASE=localhost/lcd-offline/debian:bookworm-r1
FROM ${BASE}
ARG DEBIAN_FRONTEND=noninteractive
# wget: the compose file's health check calls it (busybox has it in the alpine image)
RUN apt-get update \
 && apt-get install -y --no-install-recommends nginx wget \
 && rm -rf /var/lib/apt/lists/* \
 && ln -sf /dev/stdout /var/log/nginx/access.log \
 && ln -sf /dev/stderr /var/log/nginx/error.log
EXPOSE 80
# SIGQUIT: nginx finishes the requests in flight before it exits (as the official image)
STOPSIGNAL SIGQUIT
CMD ["nginx", "-g", "daemon off;"]
