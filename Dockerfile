# syntax=docker/dockerfile:1
# chaoslab serve in a container: a Rust build stage and a slim runtime.
# The database lives on a volume at /var/lib/chaoslab (see docker-compose.yml).

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY worker worker
COPY server server
COPY migrations migrations
COPY openapi openapi
COPY tests tests
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p chaoslab-server \
    && cp target/release/chaoslab /usr/local/bin/chaoslab

FROM debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/chaoslab chaoslab \
    && mkdir -p /var/lib/chaoslab \
    && chown chaoslab:chaoslab /var/lib/chaoslab
COPY --from=build /usr/local/bin/chaoslab /usr/local/bin/chaoslab
USER chaoslab
ENV CHAOSLAB_BIND=0.0.0.0:8080 \
    CHAOSLAB_DATABASE=/var/lib/chaoslab/chaoslab.db
VOLUME /var/lib/chaoslab
EXPOSE 8080
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
ENTRYPOINT ["chaoslab"]
CMD ["serve"]
