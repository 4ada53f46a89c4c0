#!/usr/bin/env bash
# The CUDA check, in under 5 minutes on a machine with a GPU: the CUDA tests (pytest -m cuda), then the
# simulator and training benchmarks as one table against the goals (benchmarks/gpu_check.py).
#
#   bash benchmarks/gpu_check.sh [OUT_DIR]   # OUT_DIR (default runs/gpu_check): tests.log, check.md, check.json
#
# It uses $PYTHON (default python3) with this checkout's src/ on PYTHONPATH, so a machine whose python
# already has a CUDA build of torch needs no install; docs/benchmarks.md says how to bring what is missing.
# Without CUDA it stops at once with one line and exit code 1.
set -uo pipefail
cd "$(dirname "$0")/.." || exit 1
out="${1:-runs/gpu_check}"
py="${PYTHON:-python3}"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
fail() {
    echo "gpu_check: $*" >&2
    exit 1
}
"$py" -c 'import torch' 2>/dev/null || fail "$py cannot import torch"
"$py" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null ||
    fail "torch $("$py" -c 'import torch; print(torch.__version__)') sees no CUDA device; run this on a machine with a GPU"
missing=$("$py" -c '
import importlib.util
need = ["numpy", "scipy", "PIL", "matplotlib", "imageio", "typer", "rich", "pydantic", "yaml", "tensorboard", "pytest"]
print(" ".join(n for n in need if importlib.util.find_spec(n) is None))')
[ -z "$missing" ] || fail "$py lacks $missing (pip install -e '.[test]', or carry wheels as docs/benchmarks.md says)"
mkdir -p "$out" || fail "cannot write $out"
"$py" -m pytest -q -m cuda -p no:cacheprovider tests/test_device.py 2>&1 | tee "$out/tests.log"
tests=${PIPESTATUS[0]}
"$py" benchmarks/gpu_check.py --json "$out/check.json" | tee "$out/check.md"
bench=${PIPESTATUS[0]}
if [ "$tests" -eq 0 ]; then echo "CUDA tests: passed"; else echo "CUDA tests: FAILED (exit $tests; $out/tests.log)"; fi
[ "$tests" -eq 0 ] && [ "$bench" -eq 0 ]
