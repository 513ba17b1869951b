# docker compose -f docker/compose.yaml up --build
services:
  skupatch:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    ports:
      - "50051:50051"   # gRPC (reflection + grpc.health.v1 on)
      - "9090:9090"     # Prometheus metrics
    environment:
      SKUPATCH_MAX_BATCH_SIZE: "8"
      SKUPATCH_MAX_WAIT_MS: "4"
      SKUPATCH_MAX_QUEUE: "128"
      # SKUPATCH_AUTH_TOKEN_FILE: /run/secrets/skupatch_token
    volumes:
      - skupatch-data:/var/lib/skupatch/data
    stop_grace_period: 30s
    restart: unless-stopped
volumes:
  skupatch-data:
