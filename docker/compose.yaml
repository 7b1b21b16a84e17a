# Untested here (no Docker engine on the build machines). From the repository root:
#   docker compose -f docker/compose.yaml build
#   # the first admin token (a container listens on 0.0.0.0, which serve refuses to do
#   # without one; the secret is printed once):
#   docker compose -f docker/compose.yaml run --rm flexstate token create --name ops --role admin
#   docker compose -f docker/compose.yaml up
# For TLS, mount the certificate and key and set FLEXSTATE_TLS_CERT / FLEXSTATE_TLS_KEY
# (README, "Deploying on a cell network").
services:
  flexstate:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "50051:50051"   # gRPC: flexstate.v1.EstimationService, health, reflection
      - "8080:8080"     # REST /api/v1, /openapi.json, /healthz, /readyz, /metrics
    volumes:
      - flexstate-data:/var/lib/flexstate
    stop_grace_period: 15s
    restart: unless-stopped
volumes:
  flexstate-data:
