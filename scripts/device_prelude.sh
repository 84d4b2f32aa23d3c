# Sourced by the device-call scripts (scripts/device_*.sh, after the wheel calls): the installed
# stack and this checkout on the path, $O (= $OUT) for the results, and `quiet` to drop warp's
# kernel-loading lines from a log.
set -u
. /tmp/site/env.sh
bash scripts/device_install.sh >/dev/null 2>&1
O=${OUT:-/tmp/out}; mkdir -p "$O"
export PYTHONWARNINGS=ignore
quiet() { grep -v "^Module \|^Warp \|^   " ; }
