#!/bin/bash
# The GPU checks of the update-speed issue, as one prepared script (a few minutes): the CUDA
# tests, then the rollout and the end-to-end update benchmarks on the card beside the CPU, in the
# same process for the update (interleaved repeats). Needs a CUDA build of torch in .venv (the
# make install default is the CPU build: make clean install TORCH_INDEX=<a CUDA wheel index>).
#   bash experiments/gpu_benchmarks.sh [OUT_DIR]        # OUT_DIR default: outputs/gpu_benchmarks
set -euo pipefail
PY=${PY:-.venv/bin/python}
OUT=${1:-outputs/gpu_benchmarks}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/card.txt"
$PY -c "import torch; assert torch.cuda.is_available(), 'this torch has no CUDA'; print(torch.__version__, torch.cuda.get_device_name())" | tee -a "$OUT/card.txt"
$PY -m pytest -q -m gpu tests 2>&1 | tee "$OUT/pytest_gpu.txt"
for shared in "" "--shared-kernel"; do
  $PY -m gpreps.bench.rollout --particles 10000 --inducing 200 --input-dim 15 --output-dim 10 \
      --steps 20 --device cuda --json $shared | tee -a "$OUT/rollout_cuda.jsonl"
done
$PY -m gpreps.bench.update --task throwing --episodes 40 --repeats 3 \
    --compare algorithm.source.device=cuda --json | tee "$OUT/update_throwing.txt"
$PY -m gpreps.bench.update --task cannon --episodes 40 --repeats 3 \
    --compare algorithm.source.device=cuda --json | tee "$OUT/update_cannon.txt"
