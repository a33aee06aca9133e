# syntax=docker/dockerfile:1
# farsight sidecar image. Build from the repository root (BuildKit, the default of
# `docker build` and `docker compose`; it reads deploy/Dockerfile.dockerignore):
#
#   docker build -f deploy/Dockerfile -t farsight .
#   docker run --rm -p 127.0.0.1:50051:50051 -p 127.0.0.1:8080:8080 farsight
#
# Stage 1 (build): Debian 12 with Rust; the project's own set-up (deploy/setup.sh) installs the
#   build packages and prepares ONNX Runtime and the models into /opt/farsight exactly as on a
#   developer machine (SHA-256 pinned, converted and checked); then a release build.
# Stage 2 (runtime): Debian 12 slim with the OpenCV 4.6 runtime libraries, the binary, ONNX
#   Runtime (21 MB) and the two models the default configuration uses (CenterNet 8 MB,
#   ESRGAN-slim 1 MB); no compilers, venvs or downloads. Own models: mount them and point
#   FARSIGHT__DETECT__FAR__MODEL etc. at them (docs/CONFIG.md, "Your own YOLO weights").

# The locked dependencies (tonic 0.14, opencv 0.101) need Rust >= 1.88.
ARG RUST_VERSION=1.88

FROM rust:${RUST_VERSION}-bookworm AS build
ENV DEBIAN_FRONTEND=noninteractive \
    FARSIGHT_CACHE=/opt/farsight \
    CARGO_TERM_COLOR=never
# What deploy/setup.sh expects on PATH besides cargo: CPython 3.11 with pip and venv, npm.
# Debian 12's versions, unpinned on purpose (point releases replace them): hadolint DL3008.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-pip python3-venv npm \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# Models first, in their own layer: it is rebuilt only when the set-up scripts change.
# (The Prometheus package and the Python client are for tests and examples: skipped here.)
COPY deploy/setup.sh deploy/models.sh deploy/models.sha256 deploy/mcap-tools.sh deploy/mcap-tools.lock deploy/
COPY deploy/convert/ deploy/convert/
COPY tests/fixtures/centernet_reference.json tests/fixtures/
RUN FARSIGHT_SETUP_SKIP_PROMETHEUS=1 FARSIGHT_SETUP_SKIP_CLIENT=1 bash deploy/setup.sh \
 && rm -rf /opt/farsight/venv-tf /opt/farsight/downloads
COPY . .
RUN cargo build --release --locked --bin farsight \
 && install -m 0755 target/release/farsight /usr/local/bin/farsight

FROM debian:12-slim AS runtime
ENV DEBIAN_FRONTEND=noninteractive
# OpenCV modules the binary links (core, imgproc, imgcodecs, calib3d; features2d and flann come
# with calib3d); FFmpeg's libavcodec, libavformat, libavutil and libswscale (video recordings); curl for the
# health check.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends \
      libopencv-core406 libopencv-imgproc406 libopencv-imgcodecs406 libopencv-calib3d406 \
      libavcodec59 libavformat59 libavutil57 libswscale6 \
      curl ca-certificates \
 && rm -rf /var/lib/apt/lists/*
# A fixed uid/gid, so a host directory mounted at /var/lib/farsight can be chowned to it.
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/farsight --create-home \
      --shell /usr/sbin/nologin farsight
# The set-up cache layout: ort/libonnxruntime.so.1.22.1 and models/*.onnx, found through
# FARSIGHT_CACHE by the embedded default configuration (runtime.ort_dylib, models.dir = "").
COPY --from=build /opt/farsight/ort/ /opt/farsight/ort/
COPY --from=build /opt/farsight/models/centernet.onnx /opt/farsight/models/esrgan-slim-x4.onnx /opt/farsight/models/
COPY --from=build /usr/local/bin/farsight /usr/local/bin/farsight
ENV FARSIGHT_CACHE=/opt/farsight \
    FARSIGHT__LOG__FORMAT=json
USER 10001:10001
WORKDIR /var/lib/farsight
# /var/lib/farsight: state (the learner's SQLite file).
VOLUME ["/var/lib/farsight"]
# 50051 gRPC, 8080 HTTP (/healthz, /readyz, /metrics, POST /v1/detect).
EXPOSE 50051 8080
# Ready = every worker loaded its models (503 until then).
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD ["curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/readyz"]
# SIGTERM: stop accepting, finish in-flight work within server.shutdown_grace_s (10 s), exit 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/farsight"]
# Inside a container, listen on all interfaces (publish the ports on loopback, see compose).
CMD ["serve", "--grpc-addr", "0.0.0.0:50051", "--http-addr", "0.0.0.0:8080", "--db", "/var/lib/farsight/learner.db"]
