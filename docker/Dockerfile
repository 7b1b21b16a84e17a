# flexstate: multi-stage build. Untested here (no Docker engine on the build machines); the
# commands are the README's. Build from the repository root:
#   docker build -f docker/Dockerfile -t flexstate .
# The server listens on 0.0.0.0 here, so it needs a token in its database first (serve
# refuses an open non-loopback listener):
#   docker run --rm -v flexstate-data:/var/lib/flexstate flexstate token create --name ops --role admin
# ring (TLS) and jemalloc build from C sources: gcc is in the slim image, make is added.
FROM rust:1.95-slim-bookworm AS build
# jemalloc's options come from .cargo/config.toml, which the COPY brings along.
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
