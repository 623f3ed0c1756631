# chaoslab serve with its SQLite database on a named volume:
#
#   CHAOSLAB_TOKEN=$(openssl rand -hex 16) docker compose up -d --build
#
# or on PostgreSQL, which any number of servers (on any machine) can share,
# with the `postgres` profile:
#
#   CHAOSLAB_TOKEN=... CHAOSLAB_POSTGRES_PASSWORD=$(openssl rand -hex 16) \
#     docker compose --profile postgres up -d --build chaoslab-postgres
#
# (naming the service starts it and its database only; the SQLite server
# stays off). The servers listen on all interfaces inside their
# containers, so they insist on a bearer token; their ports are published
# on the host's loopback only, the SQLite one on CHAOSLAB_PORT (8080), the
# PostgreSQL one on CHAOSLAB_POSTGRES_PORT (8081). PostgreSQL itself is not
# published: servers on other machines reach it however the lab's network
# allows, with the same URL.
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

  postgres:
    profiles: ["postgres"]
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: chaoslab
      POSTGRES_DB: chaoslab
      POSTGRES_PASSWORD: ${CHAOSLAB_POSTGRES_PASSWORD:-}
    volumes:
      - chaoslab-postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "chaoslab", "-d", "chaoslab"]
      interval: 5s
      timeout: 3s
      retries: 10

  chaoslab-postgres:
    profiles: ["postgres"]
    build: .
    image: chaoslab:latest
    restart: unless-stopped
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      CHAOSLAB_TOKEN: ${CHAOSLAB_TOKEN:?set CHAOSLAB_TOKEN to the bearer token clients will send}
      CHAOSLAB_BIND: 0.0.0.0:8080
      CHAOSLAB_DATABASE: postgres://chaoslab:${CHAOSLAB_POSTGRES_PASSWORD:-}@postgres:5432/chaoslab
      CHAOSLAB_LOG: ${CHAOSLAB_LOG:-info}
    ports:
      - "127.0.0.1:${CHAOSLAB_POSTGRES_PORT:-8081}:8080"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/healthz"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 5s
    stop_signal: SIGTERM
    stop_grace_period: 30s

volumes:
  chaoslab-data:
  chaoslab-postgres:
