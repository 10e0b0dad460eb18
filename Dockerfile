# PrivLLMSwarm: one image for every role (party daemons, simulator, UAV nodes, the one-shot setup).
# docker compose up builds it; see docker-compose.yml and docs/deployment.md.
FROM python:3.11-slim

# MuJoCo's headless rendering libraries (the simulator runs without a display; rendering is optional).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libegl1 libosmesa6 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# torch first and from the CPU index: a plain `pip install torch` pulls a multi-GB CUDA build.
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY protocol protocol
COPY parties parties
COPY operator_station operator_station
COPY compute_server compute_server
COPY uav_node uav_node
COPY scenarios scenarios
COPY privswarm privswarm
COPY command_model command_model
RUN pip install --no-cache-dir .

# Three party processes and the nodes share a host's cores: one BLAS/torch thread each (see README).
ENV OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONUNBUFFERED=1 MUJOCO_GL=osmesa
RUN useradd --create-home --uid 10001 privswarm && mkdir -p /deploy /data && chown privswarm /deploy /data
USER privswarm
# Each service overrides the command; the default shows what is installed.
CMD ["privswarm", "--help"]
