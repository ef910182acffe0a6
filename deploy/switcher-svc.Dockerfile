# switcher-svc: built with the workspace's toolchain, run from a slim image as an unprivileged user. The
# experience log lives in /var/lib/lap (a volume); an empty one starts from the seed set built into the binary.
# Build from the repository root: docker build -f deploy/switcher-svc.Dockerfile .
FROM rust:1.95-bookworm AS build
WORKDIR /src
# The whole workspace: cargo resolves every member, and Cargo.lock pins the dependencies.
COPY Cargo.toml Cargo.lock rustfmt.toml ./
COPY proto proto
COPY planner-svc planner-svc
COPY switcher-svc switcher-svc
COPY svc-common svc-common
COPY sim sim
COPY tests tests
RUN cargo build --release --locked -p switcher-svc --bin switcher-svc

FROM debian:bookworm-slim
# CA certificates for HTTPS to a hosted language model; curl for the healthcheck.
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates curl \
    && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 lap && mkdir -p /var/lib/lap && chown lap /var/lib/lap
COPY --from=build /src/target/release/switcher-svc /usr/local/bin/switcher-svc
USER lap
VOLUME /var/lib/lap
EXPOSE 8090
ENTRYPOINT ["switcher-svc"]
CMD ["--config", "/etc/lap/config/switcher.json"]
