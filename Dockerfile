# shapegen on a GPU machine: Cycles renders on CUDA/OptiX, the trainer on CUDA.
#   docker build -t shapegen .
#   docker run --gpus all -v /data:/data shapegen build /data/ShapeNetCore.v2 --out /data/out --device gpu
# (Written for a standard Docker engine; none runs on the development machines, so this
# file is kept plain and is not built in CI.)
FROM nvidia/cuda:12.4.1-runtime-ubuntu22.04

ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1 \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
# Python 3.11 (bpy 5.0.1 ships for CPython 3.11 only) and the libraries bpy needs headless.
RUN apt-get update && apt-get install -y --no-install-recommends \
        software-properties-common ca-certificates \
    && add-apt-repository -y ppa:deadsnakes/ppa && apt-get update \
    && apt-get install -y --no-install-recommends \
        python3.11 python3.11-venv python3.11-dev \
        libx11-6 libxi6 libxxf86vm1 libxfixes3 libxrender1 libxkbcommon0 libsm6 libice6 \
        libgl1 libegl1 libglu1-mesa libgomp1 libxext6 \
    && rm -rf /var/lib/apt/lists/*
RUN python3.11 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY . /src
# The locked versions (requirements.lock) as constraints, all but torch: a GPU image wants the
# CUDA build the index gives for this platform, not the lock's CPU build.
RUN grep -vE '^(torch|pip)==' requirements.lock > /tmp/constraints.txt \
    && pip install --no-cache-dir "$(grep -E '^pip==' requirements.lock)" \
    && pip install --no-cache-dir -c /tmp/constraints.txt ".[train,ray,slurm]"
ENTRYPOINT ["shapegen"]
CMD ["--help"]
