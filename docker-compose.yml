# chaoslab serve with its SQLite database on a named volume.
#
#   CHAOSLAB_TOKEN=$(openssl rand -hex 16) docker compose up -d --build
#
# The server listens on all interfaces inside the container, so it insists
# on a bearer token; the port is published on the host's loopback only.
services:
  chaoslab:
    build: .
    image: chaoslab:latest
    restart: unless-stopped
    environment:
      CHAOSLAB_TOKEN: ${CHAOSLAB_TOKEN:?set CHAOSLAB_TOKEN to the bearer token clients will send}
      CHAOSLAB_BIND: 0.0.0.0:8080
      CHAOSLAB_DATABASE: /var/lib/chaoslab/chaoslab.db
      CHAOSLAB_LOG: ${CHAOSLAB_LOG:-info}
    ports:
      - "127.0.0.1:${CHAOSLAB_PORT:-8080}:8080"
    volumes:
      - chaoslab-data:/var/lib/chaoslab
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/healthz"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 5s
    # Running jobs are requeued on SIGTERM; give them time to stop.
    stop_signal: SIGTERM
    stop_grace_period: 30s

volumes:
  chaoslab-data:
