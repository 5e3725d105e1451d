# syntax=docker/dockerfile:1
# sm4depth-server in a container: a build stage with the README's packages, a slim runtime stage
# with only the shared libraries the two binaries need, a non-root user, nothing written to the
# root filesystem (it runs with --read-only), the checkpoint mounted at /models/best_ckpt (never
# baked in), and a HEALTHCHECK through grpc.health.v1 (`sm4depth health`).
#
#   docker build -t sm4depth .                    (podman: podman build --format docker ...)
#   docker run --read-only -v "$PWD/models:/models:ro" -p 50051:50051 -p 9090:9090 sm4depth
#   docker stop -t 40 CONTAINER                   (SIGTERM: drains frames in flight, exit 0)
#
# CUDA variant (cannot be built on the development machines; see docs/DEPLOY.md):
#   docker build --build-arg VARIANT=cuda -t sm4depth:cuda .
#   docker run --gpus all ... sm4depth:cuda --checkpoint /models/best_ckpt --device cuda
# It builds against a CUDA LibTorch distribution (LIBTORCH_URL, the same 1.13 API as Debian's)
# with Debian's CUDA toolkit, and carries LibTorch's own CUDA runtime, cuBLAS and cuDNN into the
# runtime stage; the NVIDIA Container Toolkit mounts the host's driver. The image sets no
# NVIDIA_VISIBLE_DEVICES: `--gpus`, CDI or Kubernetes' device plugin choose the GPUs (set in the
# image, it would hand every GPU to CPU containers on nodes whose default runtime is nvidia).
#
# Layer order: packages first (a source change rebuilds only the last build layer), ccache in a
# build cache mount (a rebuild after a small change recompiles only what changed).

ARG VARIANT=cpu
ARG BUILD_BASE=debian:bookworm
ARG RUNTIME_BASE=debian:bookworm-slim

FROM ${BUILD_BASE} AS build
ARG VARIANT
ARG LIBTORCH_URL=https://download.pytorch.org/libtorch/cu117/libtorch-cxx11-abi-shared-with-deps-1.13.1%2Bcu117.zip
WORKDIR /src
COPY scripts/install-deps.sh scripts/install-deps.sh
RUN set -eu; \
    if [ "$VARIANT" = cuda ]; then \
      sed -i 's/^Components: main$/Components: main contrib non-free non-free-firmware/' \
        /etc/apt/sources.list.d/debian.sources 2>/dev/null || \
      sed -i 's/ main$/ main contrib non-free non-free-firmware/' /etc/apt/sources.list; \
      SM4DEPTH_DEPS=build SM4DEPTH_TORCH=none bash scripts/install-deps.sh; \
      apt-get install -y -qq --no-install-recommends nvidia-cuda-toolkit curl unzip >/dev/null; \
      curl -fsSL "$LIBTORCH_URL" -o /tmp/libtorch.zip; \
      unzip -q /tmp/libtorch.zip -d /opt; rm /tmp/libtorch.zip; \
    elif [ "$VARIANT" = cpu ]; then \
      SM4DEPTH_DEPS=build bash scripts/install-deps.sh; \
    else \
      echo "VARIANT is cpu or cuda, not '$VARIANT'" >&2; exit 2; \
    fi; \
    rm -rf /var/lib/apt/lists/*
COPY . .
RUN --mount=type=cache,target=/root/.ccache set -eu; \
    torch=""; \
    if [ "$VARIANT" = cuda ]; then torch="-DTorch_DIR=/opt/libtorch/share/cmake/Torch"; fi; \
    cmake -S . -B /build -G Ninja -DCMAKE_BUILD_TYPE=Release -DSM4DEPTH_BUILD_TESTS=OFF \
      -DSM4DEPTH_BUILD_BENCH=OFF $torch >/dev/null; \
    CCACHE_DIR=/root/.ccache cmake --build /build --target sm4depth sm4depth-server \
      --parallel "$(nproc)"; \
    mkdir -p /out/bin /out/lib; \
    cp /build/bin/sm4depth /build/bin/sm4depth-server /out/bin/; \
    if [ "$VARIANT" = cuda ]; then cp -a /opt/libtorch/lib/. /out/lib/; fi

FROM ${RUNTIME_BASE} AS runtime
ARG VARIANT
# The libraries the binaries link (readelf NEEDED), by package; apt brings what those need.
# deploy/test-image.sh checks with ldd inside the image that nothing is missing.
RUN set -eu; \
    torch="libtorch1.13 libopenblas0-openmp"; \
    if [ "$VARIANT" = cuda ]; then torch="libgomp1"; fi; \
    apt-get update -qq; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $torch \
      libopencv-core406 libopencv-imgproc406 libopencv-imgcodecs406 libopencv-videoio406 \
      libopencv-calib3d406 libgrpc++1.51 libgrpc29 libprotobuf32 libabsl20220623 \
      libspdlog1.10 libfmt9 libmicrohttpd12 libopenexr-3-1-30 libjemalloc2 libsleef3 >/dev/null; \
    rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb /var/log/apt /var/log/dpkg.log; \
    groupadd --system --gid 10001 sm4depth; \
    useradd --system --uid 10001 --gid 10001 --no-create-home --home-dir /nonexistent \
      --shell /usr/sbin/nologin sm4depth; \
    mkdir -p /models
COPY --from=build /out/bin/ /usr/local/bin/
# Empty for the CPU variant; LibTorch's CUDA libraries for the other (the binaries' RUNPATH).
COPY --from=build /out/lib/ /opt/libtorch/lib/
# Plain text on the pod's address needs --insecure (SM4DEPTH_INSECURE=1): the image is meant to
# run behind a network boundary (a NetworkPolicy, a mesh's mTLS). For TLS mount a certificate
# and give --tls-cert/--tls-key (and --tls-client-ca, --auth-token-file): docs/SECURITY.md.
ENV SM4DEPTH_LISTEN=0.0.0.0:50051 \
    SM4DEPTH_METRICS_LISTEN=0.0.0.0:9090 \
    SM4DEPTH_INSECURE=1
USER 10001:10001
EXPOSE 50051 9090
VOLUME ["/models"]
# SERVING only once the model is loaded and warmed up (the real checkpoint: tens of seconds).
HEALTHCHECK --interval=10s --timeout=6s --start-period=180s --retries=3 \
  CMD ["sm4depth", "health", "-q", "--timeout", "5"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["sm4depth-server"]
CMD ["--checkpoint", "/models/best_ckpt"]
