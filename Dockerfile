# The project image: Prefect's base image (the same Prefect as pyproject.toml) plus a CPU
# build of torch and this project. Workers and the deploy job run it.
#
#   docker build -t ace-lsr:dev .
#   docker build -t ace-lsr:gpu --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 .
#
# The GPU variant needs a CUDA build of torch 2.13.0 from that index and, at run time, the
# NVIDIA container toolkit (the `worker-gpu` service of docker-compose.yml, profile `gpu`); the code uses the GPU when
# torch sees one.
FROM prefecthq/prefect:3.9.4-python3.11

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --no-cache-dir "torch==2.13.0" --index-url "${TORCH_INDEX}"

WORKDIR /app
COPY pyproject.toml README.md ./
COPY sim ./sim
COPY ace_tasks ./ace_tasks
COPY storage ./storage
COPY configs ./configs
COPY flows ./flows
COPY ops ./ops
COPY prefect.yaml ./
COPY docker/mlflow-auth.ini ./docker/
RUN pip install --no-cache-dir -e .

# Run as an unprivileged user: the code, its home (ACE_HOME: the local copy of the bucket's
# artifacts) and the MLflow server's user store belong to it.
RUN useradd --create-home --uid 1000 ace && mkdir -p /home/ace/ace /home/ace/mlflow-auth \
    && chown -R ace:ace /app /home/ace
USER ace

ENV ACE_HOME=/home/ace/ace \
    PREFECT_RESULTS_LOCAL_STORAGE_PATH=/home/ace/ace/prefect-results \
    MLFLOW_DISABLE_TELEMETRY=true \
    DO_NOT_TRACK=1
