# mapswarm: the server with its default models, MNIST and the dashboard.
#   docker build -t mapswarm .
#   docker run -p 8080:8080 -v mapswarm-data:/data mapswarm
# Trainings on a GPU (README "Training on a GPU"): build with the wgpu backend and give the
# container the GPU and its Vulkan driver, e.g. with NVIDIA's container toolkit
#   docker build --build-arg FEATURES=wgpu -t mapswarm:wgpu .
#   docker run --gpus all -e NVIDIA_DRIVER_CAPABILITIES=compute,graphics,utility \
#     -e MAPSWARM_TRAINING_DEVICE=wgpu -p 8080:8080 -v mapswarm-data:/data mapswarm:wgpu
FROM rust:1.95-bookworm AS builder
# Cargo features: empty (the CPU only) or wgpu.
ARG FEATURES=""
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY server server
COPY web web
COPY assets assets
RUN cargo build --release --locked --bin mapswarm ${FEATURES:+--features "$FEATURES"}

FROM debian:bookworm-slim
ARG FEATURES=""
# wgpu opens the Vulkan loader at run time; the GPU's driver comes with the container runtime.
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates curl \
        $(case "$FEATURES" in *wgpu*) echo libvulkan1;; esac) \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --create-home --uid 10001 mapswarm \
    && mkdir -p /data && chown mapswarm /data
COPY --from=builder /src/target/release/mapswarm /usr/local/bin/mapswarm
COPY --from=builder /src/assets /opt/mapswarm/assets
ENV MAPSWARM_ASSETS=/opt/mapswarm/assets
USER mapswarm
WORKDIR /home/mapswarm
VOLUME ["/data"]
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s CMD curl -fsS http://127.0.0.1:8080/api/health || exit 1
CMD ["mapswarm", "serve", "--bind", "0.0.0.0:8080", "--data", "/data"]
