# PrivLLMSwarm: one image for every role (setup, party daemons, simulator, UAV nodes); docs/deployment.md.
#
# Two stages: the builder has a compiler and pip, and makes the virtual environment /opt/privswarm (torch's CPU
# build, the run-time dependencies of deploy/image-requirements.txt, the project, the native ring kernel built
# with portable flags); the final stage is the base image with Debian's Python and that environment only: no
# compiler, no pip, no source tree, no .git.
#
# Build arguments:
#   BASE_IMAGE       the Debian 12 image both stages start from (default debian:bookworm-slim); a machine that
#                    cannot pull from Docker Hub builds one with scripts/make_base_image.sh
#   PIP_OFFLINE      1: install only from the wheels in deploy/wheelhouse/ (scripts/compose_check.sh fetches them
#                    with `pip download`), never from an index; 0 (default): PyPI, and torch from TORCH_INDEX_URL
#   TORCH_INDEX_URL  where torch's CPU build comes from when PIP_OFFLINE=0 (PyPI's own torch is a CUDA build)
ARG BASE_IMAGE=debian:bookworm-slim

FROM ${BASE_IMAGE} AS builder
ARG PIP_OFFLINE=0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/privswarm
ENV PATH=/opt/privswarm/bin:$PATH PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
COPY deploy/wheelhouse/ /wheelhouse/
COPY deploy/image-requirements.txt /tmp/image-requirements.txt
# torch first, alone: from the CPU index (or the wheelhouse), so that nothing pulls PyPI's CUDA build.
RUN if [ "$PIP_OFFLINE" = 1 ]; then set -- --no-index --find-links /wheelhouse; \
    else set -- --index-url "$TORCH_INDEX_URL"; fi; \
    pip install "$@" "$(grep '^torch==' /tmp/image-requirements.txt)"
RUN if [ "$PIP_OFFLINE" = 1 ]; then set -- --no-index --find-links /wheelhouse; fi; \
    pip install "$@" -r /tmp/image-requirements.txt
WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY parties parties
COPY operator_station operator_station
COPY compute_server compute_server
COPY uav_node uav_node
COPY scenarios scenarios
COPY privswarm privswarm
COPY command_model command_model
RUN pip install --no-deps --no-build-isolation . \
    && python -m protocol.mpc.native --out /opt/privswarm/native/ring_gemm.so
# The shipped model's plaintext weights go only into the setup image, which shares them among the parties: a
# party's or a UAV's container must hold no copy (it keeps the tokenizer and config, which the UAVs use).
RUN site=$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])') \
    && cp -r command_model/default /model \
    && rm "$site/command_model/default/model.safetensors"
# What no process of the deployment uses: torch's C++ headers, its test binaries and tests (its shared-memory
# manager stays) and its libraries' symbol tables (`strip --strip-unneeded` keeps the dynamic symbols); every
# MAVLink dialect but MAVLink 2's common one (the only one the project imports) and pymavlink's code generator;
# then pip and setuptools themselves.  The project's own tests are not installed at all.
RUN site=$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])') \
    && rm -rf "$site/torch/include" "$site/torch/test" \
    && find "$site/torch/bin" -mindepth 1 -not -name torch_shm_manager -delete \
    && find "$site/torch/lib" -name '*.so*' -exec strip --strip-unneeded {} + \
    && rm -rf "$site/pymavlink/dialects/v10" "$site/pymavlink/generator" \
    && find "$site/pymavlink/dialects/v20" -maxdepth 1 -type f -not -name '__init__.py' -not -name 'common.py' -delete \
    && python -c 'from pymavlink.dialects.v20 import common; import torch; torch.ones(2) @ torch.ones(2)' \
    && pip uninstall -y pip setuptools >/dev/null

FROM ${BASE_IMAGE} AS runtime
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 \
    && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin
COPY --from=builder /opt/privswarm /opt/privswarm
# One BLAS/torch thread per process (the parties and nodes share a host's cores); the native ring kernel built in
# the builder (no compiler here); a home on the writable /tmp (the root filesystem is read-only in compose).
ENV PATH=/opt/privswarm/bin:$PATH OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 PRIVSWARM_NATIVE_LIB=/opt/privswarm/native/ring_gemm.so HOME=/tmp \
    HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
# /data: where the simulator and the nodes write; a compose volume mounted there starts as this directory, so
# the role's own uid may write in it (each such volume is one service's only).
RUN mkdir -m 1777 /data
# No USER in compose: docker-compose.yml gives every role its own uid; anything else runs as nobody.
USER 65534:65534
WORKDIR /tmp
CMD ["privswarm", "--help"]

# The one-shot set-up (docker-compose.yml's `setup`): the runtime and the model to share (`--model /opt/privswarm/model`).
FROM runtime AS setup
COPY --from=builder /model /opt/privswarm/model

# The default target: the runtime image every other service runs.
FROM runtime
