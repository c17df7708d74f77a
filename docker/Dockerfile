# The same environment as `make install`, CPU-only, as an unprivileged user. From the repo root:
#   docker build -f docker/Dockerfile --build-arg GPREPS_GIT_COMMIT=$(git rev-parse HEAD) -t gpreps .
#   docker run --rm gpreps                                        # the test suite (make test)
#   docker run --rm -v "$PWD/outputs:/home/gpreps/gpreps/outputs" gpreps make run
# Runs write under /home/gpreps/gpreps/outputs (and multirun/): mount a host folder there (-v, as
# above), or a run is lost with the container.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends build-essential make \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 1000 gpreps
USER gpreps
WORKDIR /home/gpreps/gpreps
# The dependency layer first: `make torch` builds the .venv with pip and torch alone from the
# Makefile and constraints.txt, so a code edit (the COPY below) does not reinstall torch.
# TORCH_INDEX makes the torch step take the CPU wheel (2.13.0+cpu, which constraints.txt's
# torch==2.13.0 admits) instead of PyPI's CUDA build and its nvidia-* wheels.
COPY --chown=gpreps Makefile constraints.txt ./
RUN make torch PYTHON=python TORCH_INDEX=https://download.pytorch.org/whl/cpu
# .dockerignore keeps the host's .venv, run outputs, caches and .git out of the context
COPY --chown=gpreps . .
RUN make install PYTHON=python TORCH_INDEX=https://download.pytorch.org/whl/cpu
# Fail the build if a CUDA torch or any nvidia-* wheel got into the .venv anyway.
RUN .venv/bin/python -c "import torch, sys; v = torch.__version__; sys.exit(0 if ('+cpu' in v or torch.version.cuda is None) else 'CUDA torch in the image: ' + v)" \
    && pkgs="$(.venv/bin/python -m pip list --format=freeze)" \
    && if printf '%s\n' "$pkgs" | grep -i nvidia; then echo 'nvidia-* CUDA wheels in the image' >&2; exit 1; fi
# No .git in the image: a run records the commit the image was built from instead
# (GPREPS_GIT_COMMIT, read by gpreps.config.provenance into .hydra/invocations.jsonl).
ARG GPREPS_GIT_COMMIT=
ENV GPREPS_GIT_COMMIT=$GPREPS_GIT_COMMIT
VOLUME ["/home/gpreps/gpreps/outputs"]
CMD ["make", "test"]
