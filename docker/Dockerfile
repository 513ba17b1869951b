# skupatch runtime image that needs no image registry: FROM scratch plus a root filesystem that
# docker/build_image.sh stages from the host (the built binary, exactly the shared libraries `ldd`
# lists for it, the shipped checkpoint). Build it with:
#   bash docker/build_image.sh [path/to/skupatch]      (podman or docker; tags skupatch:latest)
# The binary is whatever you pass: `target/release/skupatch` for production, CI uses its debug
# build (dependencies optimised either way).
FROM scratch
COPY rootfs/ /
ENV SKUPATCH_LISTEN=0.0.0.0:50051 \
    SKUPATCH_METRICS_LISTEN=0.0.0.0:9090 \
    SKUPATCH_DATABASE=sqlite:///var/lib/skupatch/data/skupatch.db?mode=rwc \
    SKUPATCH_MODEL=/opt/skupatch/models/cpu \
    SKUPATCH_LOG_FORMAT=json
# nobody: no user database in a scratch image, so numeric ids.
USER 65534:65534
WORKDIR /var/lib/skupatch
VOLUME ["/var/lib/skupatch/data"]
EXPOSE 50051 9090
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/skupatch"]
CMD ["serve"]
