#!/usr/bin/env bash
# On the GPU machine (after shared/device's wheel install): put this checkout on the path with the
# same layout as `pip install .` (activeid, activeid.backends, activeid.modules) without building.
set -euo pipefail
. /tmp/site/env.sh
rm -rf /tmp/site/activeid
cp -r activeid /tmp/site/activeid
cp -r backends /tmp/site/activeid/backends
cp -r modules /tmp/site/activeid/modules
python3 -c "import activeid.backends.mujoco_warp, activeid.modules; print('activeid ok')"
