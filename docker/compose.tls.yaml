# TLS on both ports, as an override of compose.yaml:
#   docker compose -f docker/compose.yaml -f docker/compose.tls.yaml up --build
# with the server's certificate and key in docker/certs/ (server.crt, server.key; and client-ca.crt
# for mutual TLS, with LCD_TLS_CLIENT_CA below uncommented). Never commit real keys.
# REST is then https://<host>:8000 and gRPC TLS on :50051; the healthcheck uses the plain health
# port (LCD_HEALTH_PORT, /healthz and /readyz only), which needs no certificate.
services:
  lcd:
    environment:
      LCD_TLS_CERT: /run/lcd-tls/server.crt
      LCD_TLS_KEY: /run/lcd-tls/server.key
      # LCD_TLS_CLIENT_CA: /run/lcd-tls/client-ca.crt
      LCD_HEALTH_PORT: "8080"
    volumes:
      - ./certs:/run/lcd-tls:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/readyz', timeout=2)"]
