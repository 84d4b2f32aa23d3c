# Sourced by the device-call scripts (scripts/device_*.sh, after the wheel calls): the installed
# stack and this checkout on the path, $O (= $OUT) for the results, `quiet` to drop warp's
# kernel-loading and tensordict's graph-registration lines from a log, and `item` to run one
# measurement with a time limit, a stack dump when the limit cuts it, and a line in timeline.txt.
set -u
. /tmp/site/env.sh
bash scripts/device_install.sh >/dev/null 2>&1
O=${OUT:-/tmp/out}; mkdir -p "$O"
# Warp's compiled kernels from an earlier machine (the `savecache` item of device_gpu_figures.sh,
# kept in the git-ignored .warp_cache/ and carried with the last wheel call): a fresh machine then
# loads the kernels instead of compiling them for ~160 s. Warp recompiles whatever does not match.
if [ ! -d ~/.cache/warp ] && ls .warp_cache/warp_cache.tgz.* >/dev/null 2>&1; then
  mkdir -p ~/.cache && cat .warp_cache/warp_cache.tgz.* | tar -C ~/.cache -xzf - && echo "warp cache restored"
fi
# The same for inductor's cache (env.compile_step's kernels; ~50 s of compilation per env shape otherwise).
if ls .warp_cache/inductor_cache.tgz.* >/dev/null 2>&1; then
  ind=$(python3 -c "from torch._inductor.runtime.cache_dir_utils import cache_dir; print(cache_dir())" 2>/dev/null)
  if [ -n "$ind" ] && [ ! -d "$ind" ]; then
    mkdir -p "$(dirname "$ind")" && cat .warp_cache/inductor_cache.tgz.* | tar -C "$(dirname "$ind")" -xzf - \
      && echo "inductor cache restored"
  fi
fi
# Warnings off, but those saying that a CUDA graph capture or a torch.compile failed and the work
# runs eagerly: a "graphed" row must not silently be eager numbers (later entries take precedence).
export PYTHONWARNINGS="ignore,default:CUDA-graph capture,default:CUDA graph capture,default:torch.compile of,default:warp's CUDA mempool"
export PYTHONUNBUFFERED=1  # a command cut at its limit still leaves what it printed
ulimit -c 0  # a command stopped with SIGABRT writes no core file
# Python dumps every thread's stack on SIGABRT: `item` stops a command that runs past its limit
# with SIGABRT, so a cut-short log ends with where it was (compiling, autotuning, waiting...).
export PYTHONFAULTHANDLER=1
# torch 2.11 (the device image's) also prints its scan partitioner's DEBUG graphs ("V1221 ... partitioner.py:...]").
quiet() { grep --line-buffered -v "^Module \|^Warp \|^   \|\[tensordict\]\[INFO\]\|^V[0-9]\{4\} .*_higher_order_ops/partitioner.py" ; }
# item NAME LIMIT_S LINES CMD...: run CMD for at most LIMIT_S seconds (SIGABRT, then SIGKILL 20 s
# later), its output, quiet, streamed into $O/NAME.txt (so that a call cut short keeps what the item
# printed) and cut to its last LINES lines when it ends; append "NAME rc=.. seconds=..
# warp_modules_cached=.. warp_modules_compiled=.." (warp's module loads on CUDA: from the restored
# kernel cache, or compiled there) to $O/timeline.txt.
item() {
  local name=$1 limit=$2 lines=$3 start rc
  shift 3
  start=$(date +%s)
  timeout -k 20 -s ABRT "$limit" "$@" 2>&1 | tee "/tmp/$name.log" | quiet > "$O/$name.txt"
  rc=${PIPESTATUS[0]}
  tail -n "$lines" "$O/$name.txt" > "/tmp/$name.tail" && mv "/tmp/$name.tail" "$O/$name.txt"
  echo "$name rc=$rc seconds=$(( $(date +%s) - start )) limit=$limit" \
    "warp_modules_cached=$(grep -c "on device 'cuda.*(cached)" "/tmp/$name.log")" \
    "warp_modules_compiled=$(grep -c "on device 'cuda.*(compiled)" "/tmp/$name.log")" >> "$O/timeline.txt"
}
