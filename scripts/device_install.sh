#!/usr/bin/env bash
# On the GPU machine: put this checkout into TARGET (default /tmp/site, the wheel install of
# shared/device) with the same layout as `pip install .` (activeid, activeid.backends,
# activeid.modules), without building. With the default target it also checks the full stack
# imports.   bash scripts/device_install.sh [TARGET]
set -euo pipefail
target=${1:-/tmp/site}
rm -rf "$target/activeid"
cp -r activeid "$target/activeid"
cp -r backends "$target/activeid/backends"
cp -r modules "$target/activeid/modules"
if [ $# -eq 0 ]; then
  . /tmp/site/env.sh
  python3 -c "import activeid.backends.mujoco_warp, activeid.modules; print('activeid ok')"
fi
