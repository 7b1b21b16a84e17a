# Untested here (no Docker engine on the build machines). From the repository root:
#   docker compose -f docker/compose.yaml up --build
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
