#!/usr/bin/env bash
# A/B timing of the firmware tick: commit BASE (default: HEAD) against the working tree, on the
# MicroPython unix port, pinned to one CPU, interleaved (base, new, base, new) so that a change
# in the machine's load hits both sides.  Prints the drivers-stack figures of each run
# (tests/firmware/perf_tick.py "ticks", per-tick minimum over REPEATS repeats).
#
#   tools/perf_ab.sh [BASE] [REPEATS]        e.g. tools/perf_ab.sh 8a6faa8 2
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
base=${1:-HEAD}
repeats=${2:-2}
mpy="$root/.venv/bin/micropython"
[ -x "$mpy" ] || { echo "no MicroPython unix port at $mpy (make setup)" >&2; exit 2; }
pin=()
if command -v taskset >/dev/null && [ "$(nproc)" -gt 1 ]; then pin=(taskset -c 1); fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
mkdir "$tmp/base"
git -C "$root" archive "$base" | tar -x -C "$tmp/base"
run() {  # dir label
  (cd "$1" && "${pin[@]}" "$mpy" -X heapsize=64M tests/firmware/perf_tick.py ticks "$repeats") \
    | grep '^PERF ' | sed "s/^PERF /$2 /" >> "$tmp/out"
}
for i in 1 2; do
  run "$tmp/base" "base($base)"
  run "$root" "new(worktree)"
done
"$root/.venv/bin/python" - "$tmp/out" <<'PY'
import json, sys
for line in open(sys.argv[1]):
    label, js = line.split(" ", 1)
    d = json.loads(js)
    f = d["drivers"]["per_tick_min"]["firmware_us"]
    r = d["drivers"]["per_tick_min"]["raw_us"]
    lb = d["loopback"]["per_tick_min"]["raw_us"]
    print("%-22s firmware p50 %6.1f p99 %6.1f | raw p50 %6.1f p99 %6.1f | loopback p50 %5.1f"
          " p99 %5.1f | misc_pystone %d us" % (label, f["p50"], f["p99"], r["p50"], r["p99"],
                                                lb["p50"], lb["p99"],
                                                d["calibration"]["misc_pystone_us"]))
PY
