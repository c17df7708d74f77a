# The same environment as `make install`, CPU-only. Build from the repo root:
#   docker build -f docker/Dockerfile -t gpreps .
#   docker run --rm gpreps make run
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends build-essential make git \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /gpreps
COPY . .
# constraints.txt pins torch; the CPU index keeps the image free of CUDA wheels.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
    && make install PYTHON=python
CMD ["make", "test"]
