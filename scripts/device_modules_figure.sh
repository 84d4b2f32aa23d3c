#!/usr/bin/env bash
# On the GPU machine, in one call after scripts/light_wheels.sh (carry [".mw"]): issue 4's table,
# the modules with and without torch.compile, rows written into $OUT as they come.
# Usage: bash scripts/device_modules_figure.sh [extra modules_throughput.py arguments]
set -u
R=$PWD
python3 -m pip install -q --no-index --no-deps --target /tmp/s2 .mw/*.whl >/dev/null 2>&1
bash scripts/device_install.sh /tmp/s2
export PYTHONPATH=/tmp/s2 PYTHONWARNINGS=ignore
O=${OUT:-/tmp/out}; mkdir -p "$O"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$O/card.txt"
cd /tmp && python3 "$R/benchmarks/modules_throughput.py" --device cuda --num-envs 4096 --iters 5 \
  --compile "$@" 2>&1 | grep -v "^W\|^  warn" | tee "$O/modules_compile.txt"
