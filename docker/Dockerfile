# The same environment as `make install`, CPU-only. Build from the repo root:
#   docker build -f docker/Dockerfile -t gpreps .
#   docker run --rm gpreps make run
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends build-essential make git \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /gpreps
# .dockerignore keeps the host's .venv, run outputs and caches out of the context
COPY . .
# Everything goes into the .venv that `make install` builds (no torch in the system Python);
# TORCH_INDEX makes its torch step take the CPU wheel (2.13.0+cpu, which constraints.txt's
# torch==2.13.0 admits) instead of PyPI's CUDA build and its nvidia-* wheels.
RUN make install PYTHON=python TORCH_INDEX=https://download.pytorch.org/whl/cpu
# Fail the build if a CUDA torch or any nvidia-* wheel got into the .venv anyway.
RUN .venv/bin/python -c "import torch, sys; v = torch.__version__; sys.exit(0 if ('+cpu' in v or torch.version.cuda is None) else 'CUDA torch in the image: ' + v)" \
    && pkgs="$(.venv/bin/python -m pip list --format=freeze)" \
    && if printf '%s\n' "$pkgs" | grep -i nvidia; then echo 'nvidia-* CUDA wheels in the image' >&2; exit 1; fi
CMD ["make", "test"]
