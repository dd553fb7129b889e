# docker compose -f docker/compose.yaml up --build   (from the repository root)
#
# REST on :8000, gRPC on :50051; submaps persist in the named volume `lcd-data`.
# Every setting is an LCD_* variable (lcd.server.settings.Settings).
#
# The ports are published on the host's loopback only. To publish them on other
# interfaces (drop the "127.0.0.1:" prefixes), set API keys first, e.g.
#   LCD_API_KEYS=$(openssl rand -hex 24) docker compose -f docker/compose.yaml up
# (or LCD_API_KEYS_FILE pointing at a mounted file, one key a line): every call but
# /healthz and /readyz then needs `Authorization: Bearer <key>` (gRPC: the `authorization` metadata).
name: lcd

services:
  lcd:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: lcd-service:latest
    ports:
      - "127.0.0.1:8000:8000"      # REST
      - "127.0.0.1:50051:50051"    # gRPC
    environment:
      LCD_HOST: 0.0.0.0
      LCD_LOG_LEVEL: info
      LCD_MAX_BATCH_SIZE: "256"
      LCD_MAX_QUEUE_DELAY_MS: "2"
      LCD_DRAIN_TIMEOUT_S: "10"
      LCD_API_KEYS: "${LCD_API_KEYS:-}"   # empty: no authentication (loopback only, see above)
      # LCD_THREADS: "4"    # thread budget; defaults to the cores the container sees
      # LCD_MODEL: /app/models/<bundle>   # another bundle folder
    volumes:
      - lcd-data:/app/lcd-data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 60s
    restart: unless-stopped
    # longer than LCD_DRAIN_TIMEOUT_S, so a stop drains before SIGKILL
    stop_grace_period: 30s

volumes:
  lcd-data:
