#!/usr/bin/env bash
# The GPU check, prepared to run in a few minutes on one CUDA machine (no network needed):
#   1. the CUDA tests (pytest -m cuda: bf16 autocast, the CUDA losses, a CUDA run loading on the CPU);
#   2. the training step at 128x416 width 1.0 and at the demo's setting, fp32 against bf16;
#   3. depth and pose inference, eager fp32 against eager bf16, batch 1 and 8.
# It ends with a summary of the speed-up rows. Run from anywhere:
#   bash benchmarks/gpu_check.sh            # PY=/path/to/python to choose the interpreter
set -u
cd "$(dirname "$0")/.."
PY=${PY:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
OUT=${OUT:-/tmp}/vid2depth_gpu_check
mkdir -p "$OUT"

echo "== machine"
nvidia-smi --query-gpu=name,compute_cap,memory.total,driver_version --format=csv,noheader || true
"$PY" - <<'PYEOF'
import torch
from vid2depth.precision import resolve_precision
assert torch.cuda.is_available(), "no CUDA device visible to torch"
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {torch.cuda.get_device_name(0)}, "
      f"capability {torch.cuda.get_device_capability(0)}, precision auto -> {resolve_precision('auto', 'cuda')}")
PYEOF

echo "== CUDA tests"
"$PY" -m pytest -m cuda -q -p no:cacheprovider tests 2>&1 | tail -n 25
tests_rc=${PIPESTATUS[0]}

echo "== training step, fp32 vs bf16"
"$PY" benchmarks/bench_train_step.py --device cuda --steps 10 --no-loader | tee "$OUT/train_step.md"

echo "== inference, eager fp32 vs bf16"
"$PY" benchmarks/bench_infer.py --device cuda --no-onnx --threads 2 --iterations 50 | tee "$OUT/infer.md"

echo "== summary"
echo "CUDA tests: exit code $tests_rc"
grep -h -E "seconds per step|speed-up|ms per image, .*batch 1" "$OUT/train_step.md" "$OUT/infer.md"
exit "$tests_rc"
