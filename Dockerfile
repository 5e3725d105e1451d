# sm4depth image: a build stage on Debian 12 with the README's packages, a slim runtime stage.
# The checkpoint is mounted at run time (/models/best_ckpt), never baked in. (No Docker engine
# runs on the development machines: this file is checked statically; see deploy/README.md.)
FROM debian:bookworm AS build
WORKDIR /src
COPY scripts/install-deps.sh scripts/install-deps.sh
RUN bash scripts/install-deps.sh
COPY . .
RUN bash scripts/build.sh -DSM4DEPTH_BUILD_TESTS=OFF -DSM4DEPTH_BUILD_BENCH=OFF

FROM debian:bookworm-slim AS runtime
RUN apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
      --no-install-recommends libtorch1.13 libopenblas0-openmp libopencv-core406 \
      libopencv-imgproc406 libopencv-imgcodecs406 libabsl20220623 libgrpc++1.51 \
      libprotobuf32 libspdlog1.10 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/build/bin/sm4depth-server /src/build/bin/sm4depth /usr/local/bin/
RUN useradd --system --uid 10001 sm4depth
USER sm4depth
EXPOSE 50051 9090
ENTRYPOINT ["sm4depth-server", "--checkpoint", "/models/best_ckpt", "--listen", "0.0.0.0:50051", \
            "--metrics-listen", "0.0.0.0:9090"]
