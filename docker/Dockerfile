# flexstate: multi-stage build. Untested here (no Docker engine on the build machines); the
# commands are the README's. Build from the repository root:
#   docker build -f docker/Dockerfile -t flexstate .
FROM rust:1.95-slim-bookworm AS build
# jemalloc (the binary's allocator) is built from its C sources: the slim image has gcc,
# not make. Its options come from .cargo/config.toml, which the COPY brings along.
RUN apt-get update \
 && apt-get install -y --no-install-recommends make \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN cargo build --release --bin flexstate

FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /var/lib/flexstate --create-home flexstate
COPY --from=build /src/target/release/flexstate /usr/local/bin/flexstate
USER flexstate
WORKDIR /var/lib/flexstate
VOLUME ["/var/lib/flexstate"]
ENV FLEXSTATE_DATABASE=/var/lib/flexstate/flexstate.db \
    FLEXSTATE_GRPC_ADDR=0.0.0.0:50051 \
    FLEXSTATE_HTTP_ADDR=0.0.0.0:8080 \
    FLEXSTATE_LOG_FORMAT=json
EXPOSE 50051 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s \
  CMD curl -fsS http://127.0.0.1:8080/healthz || exit 1
# SIGTERM drains the run streams (final Ack, UNAVAILABLE) within the shutdown deadline.
STOPSIGNAL SIGTERM
ENTRYPOINT ["flexstate"]
CMD ["serve"]
