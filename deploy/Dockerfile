# raceline service image. Build from the repository root:
#   docker build -f deploy/Dockerfile -t raceline .
# The proto is compiled by the pure-Rust protox in build.rs: no protoc in either stage.

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin raceline --bin raceline-healthcheck \
    && cp target/release/raceline target/release/raceline-healthcheck /usr/local/bin/

# distroless: glibc and nothing else (no shell, no package manager), user 65532.
FROM gcr.io/distroless/cc-debian12:nonroot
COPY --from=build /usr/local/bin/raceline /usr/local/bin/raceline-healthcheck /usr/local/bin/
USER 65532:65532
ENV RACELINE_HTTP=0.0.0.0:8080 \
    RACELINE_GRPC=0.0.0.0:50051 \
    RACELINE_LOG_JSON=true \
    RUST_LOG=info
EXPOSE 8080 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 \
    CMD ["/usr/local/bin/raceline-healthcheck"]
ENTRYPOINT ["/usr/local/bin/raceline"]
CMD ["serve"]
