# sm4depth image: a build stage on Debian 12 with the README's packages, a slim runtime stage.
# The checkpoint is mounted at run time (/models/best_ckpt), never baked in.
FROM debian:bookworm AS build
WORKDIR /src
COPY scripts/install-deps.sh scripts/install-deps.sh
RUN bash scripts/install-deps.sh
COPY . .
RUN bash scripts/build.sh -DSM4DEPTH_BUILD_TESTS=OFF -DSM4DEPTH_BUILD_BENCH=OFF

FROM debian:bookworm-slim AS runtime
RUN apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
      --no-install-recommends libtorch1.13 libopenblas0-openmp libopencv-core406 \
      libopencv-imgproc406 libopencv-imgcodecs406 libabsl20220623 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/build/bin/sm4depth /usr/local/bin/sm4depth
RUN useradd --system --uid 10001 sm4depth
USER sm4depth
ENV SM4DEPTH_CHECKPOINT=/models/best_ckpt
ENTRYPOINT ["sm4depth"]
