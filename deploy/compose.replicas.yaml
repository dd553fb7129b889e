# docker compose -f deploy/compose.replicas.yaml up --build   (from the repository root)
#
# The scaled set-up: PostgreSQL holds the submaps, two `lcd serve` replicas share it
# (LCD_SUBMAP_STORE), and nginx spreads REST (:8000) and gRPC (:50051) over the replicas.
# Only nginx publishes ports, on the host's loopback; the replicas and the database are
# reachable on the compose network only. More replicas: copy lcd-b, add it to the LB's
# depends_on and to both upstreams of deploy/nginx.conf (tests/test_deploy.py checks that).
#
# Before publishing on other interfaces (drop the "127.0.0.1:" prefixes), set API keys, e.g.
#   LCD_API_KEYS=$(openssl rand -hex 24) LCD_PG_PASSWORD=$(openssl rand -hex 16) \
#     docker compose -f deploy/compose.replicas.yaml up --build
# every call but /healthz and /readyz then needs `Authorization: Bearer <key>` (gRPC: the
# `authorization` metadata, which nginx passes through). LCD_PG_PASSWORD goes into a URL:
# keep it URL-safe (hex). Every setting is an LCD_* variable (lcd.server.settings.Settings).
name: lcd-replicas

# one definition of a replica; each service below adds its own data volume
x-lcd: &lcd
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: lcd-service:latest
  environment:
    LCD_HOST: 0.0.0.0
    LCD_LOG_LEVEL: info
    LCD_SUBMAP_STORE: "postgresql://lcd:${LCD_PG_PASSWORD:-lcd}@postgres:5432/lcd"
    LCD_MAX_BATCH_SIZE: "256"
    LCD_MAX_QUEUE_DELAY_MS: "2"
    LCD_DRAIN_TIMEOUT_S: "10"
    LCD_API_KEYS: "${LCD_API_KEYS:-}"   # empty: no authentication (loopback only, see above)
    # LCD_THREADS: "4"    # thread budget per replica; defaults to the cores the container sees
  expose:
    - "8000"     # REST, for nginx
    - "50051"    # gRPC, for nginx
  depends_on:
    postgres:
      condition: service_healthy
  healthcheck:
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"]
    interval: 10s
    timeout: 3s
    retries: 3
    start_period: 60s
  restart: unless-stopped
  # longer than LCD_DRAIN_TIMEOUT_S, so a stop drains before SIGKILL
  stop_grace_period: 30s

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: lcd
      POSTGRES_PASSWORD: "${LCD_PG_PASSWORD:-lcd}"
      POSTGRES_DB: lcd
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U lcd -d lcd"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s
    restart: unless-stopped

  lcd-a:
    <<: *lcd
    volumes:
      - lcd-a-data:/app/lcd-data     # each replica its own local folder; the submaps live in PostgreSQL

  lcd-b:
    <<: *lcd
    volumes:
      - lcd-b-data:/app/lcd-data

  lb:
    image: nginx:1.27-alpine
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    # the host ports can be moved (LCD_LB_REST_PORT, LCD_LB_GRPC_PORT), e.g. beside another stack
    ports:
      - "127.0.0.1:${LCD_LB_REST_PORT:-8000}:8000"      # REST, spread over the replicas
      - "127.0.0.1:${LCD_LB_GRPC_PORT:-50051}:50051"    # gRPC, spread over the replicas
    # nginx resolves the upstream names when it starts: start it once every replica is ready
    # (after recreating a replica container, `docker compose restart lb`)
    depends_on:
      lcd-a:
        condition: service_healthy
      lcd-b:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/healthz"]
      interval: 10s
      timeout: 3s
      retries: 3
    restart: unless-stopped

volumes:
  pg-data:
  lcd-a-data:
  lcd-b-data:
