# skupatch: multi-stage build, slim non-root runtime. Build from the repository root:
#   docker build -f docker/Dockerfile -t skupatch .
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY migrations migrations
COPY src src
COPY benches benches
RUN cargo build --release --locked --bin skupatch

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /var/lib/skupatch --create-home skupatch
COPY --from=build /src/target/release/skupatch /usr/local/bin/skupatch
COPY models /opt/skupatch/models
USER skupatch
WORKDIR /var/lib/skupatch
ENV SKUPATCH_LISTEN=0.0.0.0:50051 \
    SKUPATCH_METRICS_LISTEN=0.0.0.0:9090 \
    SKUPATCH_DATABASE=sqlite:///var/lib/skupatch/data/skupatch.db?mode=rwc \
    SKUPATCH_MODEL=/opt/skupatch/models/cpu \
    SKUPATCH_LOG_FORMAT=json
RUN mkdir -p /var/lib/skupatch/data
VOLUME ["/var/lib/skupatch/data"]
EXPOSE 50051 9090
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/skupatch"]
CMD ["serve"]
