# A small fleet: PostgreSQL, two skupatch replicas sharing its registry, nginx balancing gRPC over them.
#   bash docker/build_image.sh target/release/skupatch     # tags skupatch:latest (FROM scratch)
#   docker compose -f docker/compose.yaml up               # or podman-compose
# Clients (WMS, picking controllers, grpcurl) talk to nginx on :50051. The embedded single-process
# mode (SQLite, no compose) stays `skupatch serve`.
services:
  postgres:
    image: postgres:15-bookworm
    environment:
      POSTGRES_USER: skupatch
      POSTGRES_PASSWORD_FILE: /run/secrets/postgres_password
      POSTGRES_DB: skupatch
    secrets: [postgres_password]
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U skupatch -d skupatch"]
      interval: 2s
      timeout: 2s
      retries: 30
    restart: unless-stopped

  replica-a: &replica
    image: skupatch:latest
    environment: &replica-env
      # The password here must match secrets/postgres_password (compose cannot splice a secret
      # into a URL; Kubernetes keeps the whole URL in a Secret, see deploy/secret.yaml).
      SKUPATCH_DATABASE: postgres://skupatch:change-me@postgres:5432/skupatch
      SKUPATCH_DATABASE_MAX_CONNECTIONS: "4"
      SKUPATCH_AUTH_TOKEN_FILE: /run/secrets/skupatch_token
      SKUPATCH_MAX_BATCH_SIZE: "8"
      SKUPATCH_MAX_QUEUE: "128"
    secrets: [skupatch_token]
    depends_on:
      postgres:
        condition: service_healthy
    stop_grace_period: 30s
    restart: unless-stopped
    # A scratch image has no shell for a healthcheck command; nginx below takes a replica out
    # after failed calls, and Kubernetes (deploy/) uses its native gRPC health probes.

  replica-b:
    <<: *replica
    environment:
      <<: *replica-env

  nginx:
    image: nginx:1.22
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "50051:50051"
    depends_on: [replica-a, replica-b]
    restart: unless-stopped

secrets:
  postgres_password:
    file: ./secrets/postgres_password      # one line: change-me (see replica-a's URL)
  skupatch_token:
    file: ./secrets/skupatch_token         # the bearer token clients send

volumes:
  postgres-data:
