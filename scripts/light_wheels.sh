#!/usr/bin/env bash
# Here: put the few wheels that the networks alone need (torchrl, tensordict and their small
# dependencies, ~4.4 MB) into .mw/ (git-ignored), so that a GPU figure that needs no simulator
# (benchmarks/modules_throughput.py) costs ONE device call instead of the five of the full stack:
#   bash scripts/light_wheels.sh
#   device call: carry [".mw"], command: bash scripts/device_modules_figure.sh
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
grep -qxF '/.mw/' .git/info/exclude 2>/dev/null || echo '/.mw/' >> .git/info/exclude
ver() { python3 -m pip show "$1" 2>/dev/null | sed -n 's/^Version: //p'; }
pins=()
for p in torchrl tensordict pyvers hoptorch cloudpickle; do pins+=("$p==$(ver "$p")"); done
rm -rf .mw && mkdir .mw
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  --platform any -d .mw "${pins[@]}"
du -sh .mw
