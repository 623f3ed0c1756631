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
#
# The `cluster` profile is the several-machines shape on one: the same
# PostgreSQL, one API-only node (`serve --slots 0`, on
# CHAOSLAB_CLUSTER_PORT, 8082) and compute-only `chaoslab worker`s, as many
# as --scale says, each with CHAOSLAB_WORKER_SLOTS slots of one thread (1):
#
#   CHAOSLAB_TOKEN=... CHAOSLAB_POSTGRES_PASSWORD=... \
#     docker compose --profile cluster up -d --build --scale worker=4 chaoslab-api worker
#
# (naming the services leaves the SQLite server off, as above). Workers
# listen on nothing; they reach the database and nothing reaches them. On
# SIGTERM a worker finishes the points in flight within its grace (30 s),
# hands the rest of its shard back and exits.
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
    profiles: ["postgres", "cluster"]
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

  chaoslab-api:
    profiles: ["cluster"]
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
      # An API-only node: the workers run the jobs.
      CHAOSLAB_SLOTS: "0"
      CHAOSLAB_LOG: ${CHAOSLAB_LOG:-info}
    ports:
      - "127.0.0.1:${CHAOSLAB_CLUSTER_PORT:-8082}:8080"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/healthz"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 5s
    stop_signal: SIGTERM
    stop_grace_period: 30s

  worker:
    profiles: ["cluster"]
    build: .
    image: chaoslab:latest
    command: ["worker"]
    restart: unless-stopped
    depends_on:
      postgres:
        condition: service_healthy
    environment:
      CHAOSLAB_DATABASE: postgres://chaoslab:${CHAOSLAB_POSTGRES_PASSWORD:-}@postgres:5432/chaoslab
      CHAOSLAB_SLOTS: ${CHAOSLAB_WORKER_SLOTS:-1}
      CHAOSLAB_SHUTDOWN_GRACE_SECONDS: "30"
      CHAOSLAB_LOG: ${CHAOSLAB_LOG:-info}
    # No listener to probe (the image's check asks for /healthz); the
    # fleet is seen through the API node's GET /v1/workers.
    healthcheck:
      disable: true
    stop_signal: SIGTERM
    # The grace, and a little more for handing the shard back.
    stop_grace_period: 35s

volumes:
  chaoslab-data:
  chaoslab-postgres:
