# planner-svc: built with the workspace's toolchain, run from a slim image as an unprivileged user.
# Build from the repository root: docker build -f deploy/planner-svc.Dockerfile .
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
RUN cargo build --release --locked -p planner-svc --bin planner-svc

FROM debian:bookworm-slim
# CA certificates for TLS to a router elsewhere.
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates && rm -rf /var/lib/apt/lists/*
RUN useradd --system --uid 10001 lap
COPY --from=build /src/target/release/planner-svc /usr/local/bin/planner-svc
USER lap
ENTRYPOINT ["planner-svc"]
CMD ["--config", "/etc/lap/config/planner.json"]
