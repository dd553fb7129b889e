# The stand-in for postgres:15 in deploy/compose.replicas.yaml when no registry is reachable
# (deploy/offline-images.sh): Debian bookworm's postgresql-15, started by postgres-entrypoint.sh,
# which honours what the compose file uses of the official image: POSTGRES_USER, POSTGRES_PASSWORD
# and POSTGRES_DB on first start, the data volume at /var/lib/postgresql/data, pg_isready on PATH.
ARG BASE=localhost/lcd-offline/debian:bookworm-r1
FROM ${BASE}
ARG DEBIAN_FRONTEND=noninteractive
# no cluster of Debian's own (/var/lib/postgresql/15/main): the entry point makes one in PGDATA
RUN mkdir -p /etc/postgresql-common/createcluster.d \
 && echo "create_main_cluster = false" > /etc/postgresql-common/createcluster.d/no-main.conf \
 && apt-get update \
 && apt-get install -y --no-install-recommends postgresql-15 \
 && rm -rf /var/lib/apt/lists/* \
 && mkdir -p /var/lib/postgresql/data /run/postgresql \
 && chown postgres:postgres /var/lib/postgresql/data /run/postgresql \
 && chmod 700 /var/lib/postgresql/data
ENV PATH="/usr/lib/postgresql/15/bin:${PATH}" \
    PGDATA=/var/lib/postgresql/data
COPY postgres-entrypoint.sh /usr/local/bin/postgres-entrypoint.sh
VOLUME ["/var/lib/postgresql/data"]
EXPOSE 5432
# SIGINT: PostgreSQL's fast shutdown (as the official image)
STOPSIGNAL SIGINT
ENTRYPOINT ["/usr/local/bin/postgres-entrypoint.sh"]
CMD ["postgres"]
