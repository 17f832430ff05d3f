# pushgen's two images, from one file (works with the legacy builder and with BuildKit):
#
#   docker build -f deploy/Dockerfile --target pushgen .          coordinator, worker, `pushgen`
#   docker build -f deploy/Dockerfile --target pushgen-trainer .  the trainer, with libtorch
#
# deploy/build-images.sh runs both. By default the binaries are compiled here from the context
# (the repository) in a Rust image, with PyPI torch for the trainer: TORCH_VARIANT=cpu (the
# CPU wheel, a small image) or cuda (PyPI's CUDA wheel; run with `--gpus all`). Where the
# binaries are built already (CI, machines without a registry), `build-images.sh --bin-dir DIR`
# stages a small context instead (SRC=src: the binaries under src/prebuilt/bin; TORCH=torch:
# their libtorch) and sets BUILD_BASE to the runtime base, so nothing is compiled in Docker.
#
# BASE is the runtime base: debian:bookworm-slim, or pushgen-base:bookworm made by
# deploy/base-image.sh (debootstrap + docker import) where no registry is reachable.
ARG BASE=debian:bookworm-slim
ARG BUILD_BASE=rust:1-bookworm

FROM ${BUILD_BASE} AS build
ARG TORCH_VARIANT=cpu
ARG CARGO_PROFILE=release
# What of the context the build stage sees: the whole repository for the source build; only
# the binaries for a prebuilt context (whose libtorch is copied once, straight into the
# trainer stage below, instead of through this stage: 4 GB written once, not twice).
ARG SRC=.
WORKDIR /src
COPY ${SRC} .
# Leaves every binary in /src/prebuilt/bin and the trainer's libtorch in /src/prebuilt/torch
# (a site-packages layout: torch/lib, and nvidia/*/lib for CUDA), whichever way they came.
RUN bash deploy/docker/build-binaries.sh

# What both images share: CA certificates (S3 over https) and the unprivileged user.
FROM ${BASE} AS runtime
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends ca-certificates \
    && apt-get clean && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --user-group --create-home --home-dir /home/pushgen pushgen \
    && mkdir -p /data && chown pushgen:pushgen /data
WORKDIR /data
ENV LANG=C.UTF-8

FROM runtime AS pushgen
COPY --from=build /src/prebuilt/bin/pushgen /src/prebuilt/bin/pushgen-coordinator /src/prebuilt/bin/pushgen-worker /usr/local/bin/
# The smoke test: each binary starts and its dynamic libraries resolve in this base.
RUN pushgen --help >/dev/null && pushgen-coordinator serve --help >/dev/null \
    && pushgen-worker --help >/dev/null
USER 10001:10001
# gRPC and metrics (the coordinator's defaults listen on loopback only; containers pass
# --listen 0.0.0.0:7070 --metrics-listen 0.0.0.0:7071, as compose.yaml and k8s/ do).
EXPOSE 7070 7071
CMD ["pushgen", "--help"]

FROM runtime AS pushgen-trainer
# The layout of the wheel's site-packages is kept so libtorch_cuda's own rpaths
# ($ORIGIN/../../nvidia/*/lib) find the CUDA libraries; the binary's rpath points at the
# build machine's path, so LD_LIBRARY_PATH names the image's. libtorch comes from the context
# (TORCH, prebuilt) or from the build stage (source build); the other one is empty
# (deploy/docker/torch holds only a README saying this).
ARG TORCH=deploy/docker/torch
COPY ${TORCH} /opt/torch
COPY --from=build /src/prebuilt/torch /opt/torch
COPY --from=build /src/prebuilt/bin/pushgen-trainer /usr/local/bin/
ENV LD_LIBRARY_PATH=/opt/torch/torch/lib
RUN pushgen-trainer --help >/dev/null && pushgen-trainer serve --help >/dev/null
USER 10001:10001
CMD ["pushgen-trainer", "--help"]
