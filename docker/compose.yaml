# Untested here (no Docker engine on the build machines); the same setup without Docker is
# tested (tests/multinode.rs) and in the README ("Several nodes on one PostgreSQL").
#
# Two flexstate nodes on one PostgreSQL: any node answers REST, a cell streams through
# either, and a cell whose node dies resumes its run through the other once the dead
# node's lease (FLEXSTATE_LEASE_S) has expired. From the repository root:
#   export FLEXSTATE_DB_PASSWORD=…            # PostgreSQL's password for flexstate
#   docker compose -f docker/compose.yaml build
#   # the schema, then the first admin token (a container listens on 0.0.0.0, which serve
#   # refuses to do without one; the secret is printed once):
#   docker compose -f docker/compose.yaml run --rm migrate
#   docker compose -f docker/compose.yaml run --rm migrate token create --name ops --role admin
#   docker compose -f docker/compose.yaml up -d
# Node A answers on 50051 (gRPC) and 8080 (HTTP), node B on 50052 and 8081; put a load
# balancer in front of both for REST (/readyz says whether a node may take traffic).
# A single node on SQLite instead: `docker compose -f docker/compose.yaml --profile single
# up flexstate`.
x-node: &node
  build:
    context: ..
    dockerfile: docker/Dockerfile
  depends_on:
    postgres:
      condition: service_healthy
    migrate:
      condition: service_completed_successfully
  stop_grace_period: 15s
  restart: unless-stopped

services:
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: flexstate
      POSTGRES_PASSWORD: ${FLEXSTATE_DB_PASSWORD:?set FLEXSTATE_DB_PASSWORD}
      POSTGRES_DB: flexstate
    volumes:
      - flexstate-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "flexstate", "-d", "flexstate"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  # Applies the migrations and exits (`flexstate migrate`): run it alone before starting
  # newer nodes in a rolling upgrade; the old ones keep serving on the newer schema.
  migrate:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["migrate"]
    environment:
      FLEXSTATE_DATABASE: postgres://flexstate:${FLEXSTATE_DB_PASSWORD}@postgres:5432/flexstate
    depends_on:
      postgres:
        condition: service_healthy

  node-a:
    <<: *node
    environment:
      FLEXSTATE_DATABASE: postgres://flexstate:${FLEXSTATE_DB_PASSWORD}@postgres:5432/flexstate
      FLEXSTATE_NODE_ID: node-a
      FLEXSTATE_LEASE_S: "3"
    ports:
      - "50051:50051"   # gRPC: flexstate.v1.EstimationService, health, reflection
      - "8080:8080"     # REST /api/v1, /openapi.json, /healthz, /readyz, /metrics

  node-b:
    <<: *node
    environment:
      FLEXSTATE_DATABASE: postgres://flexstate:${FLEXSTATE_DB_PASSWORD}@postgres:5432/flexstate
      FLEXSTATE_NODE_ID: node-b
      FLEXSTATE_LEASE_S: "3"
    ports:
      - "50052:50051"
      - "8081:8080"

  # One node on its own SQLite file (the embedded default).
  flexstate:
    profiles: ["single"]
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "50051:50051"
      - "8080:8080"
    volumes:
      - flexstate-data:/var/lib/flexstate
    stop_grace_period: 15s
    restart: unless-stopped

volumes:
  flexstate-data:
  flexstate-pg:
