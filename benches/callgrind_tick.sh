#!/usr/bin/env bash
# Instruction counts of the control tick (valgrind --tool=callgrind), which unlike wall-clock time do not
# depend on the machine's load: replays a controller trace once through the tick timer
# (crates/nscbf-control/benches/tick_trace.rs --once) collecting only inside Controller::step, and prints
# instructions per tick, per Clarabel solve, and the largest inclusive costs (docs/performance.md).
#
#   benches/callgrind_tick.sh [TRACE] [-- TICK_TRACE_OPTIONS, e.g. --set safety.solver.tol_gap=1e-6]
#
# TRACE defaults to target/traces/join_boxes.trace (`make traces` writes it).
set -euo pipefail
cd "$(dirname "$0")/.."
trace=target/traces/join_boxes.trace
if [[ $# -gt 0 && $1 != -- ]]; then trace=$1; shift; fi
[[ ${1:-} == -- ]] && shift
command -v valgrind >/dev/null || { echo "callgrind_tick.sh: valgrind is not installed (apt-get install valgrind)" >&2; exit 2; }
[[ -f $trace ]] || { echo "callgrind_tick.sh: no trace $trace (make traces)" >&2; exit 2; }
bin=$(cargo bench --locked -p nscbf-control --bench tick_trace --no-run --message-format=json 2>/dev/null \
      | python3 -c 'import json,sys; print([m["executable"] for m in map(json.loads, sys.stdin) if m.get("executable") and m["target"]["name"] == "tick_trace"][-1])')
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
valgrind --tool=callgrind --callgrind-out-file="$out/cg.out" --toggle-collect='*Controller*step*' \
    "$bin" --once "$@" "$trace" > "$out/run.txt" 2> "$out/valgrind.txt"
cat "$out/run.txt"
callgrind_annotate --inclusive=yes "$out/cg.out" > "$out/annotate.txt" 2>/dev/null
python3 - "$out/run.txt" "$out/annotate.txt" <<'PY'
import re, sys
run = open(sys.argv[1]).read()
ticks = int(re.search(r"(\d+) ticks replayed once", run).group(1))
calls = int(re.search(r"(\d+) Clarabel calls", run).group(1))
iters = int(re.search(r"(\d+) iterations", run).group(1))
rows = []
for line in open(sys.argv[2]):
    m = re.match(r"\s*([\d,]+) \(\s*[\d.]+%\)\s+\S*?:(.*?) \[", line)
    if m:
        rows.append((int(m.group(1).replace(",", "")), m.group(2)))
total = next(ir for ir, name in rows if name.endswith("Controller::step"))
solve = sum(ir for ir, name in rows if name.startswith("<clarabel::solver::core::solver::Solver") and name.endswith("::solve"))
print(f"instructions per tick: {total / ticks:,.0f} (mean of {ticks})")
if calls:
    print(f"Clarabel: {calls} solves, {iters / calls:.2f} iterations per solve, {solve / calls:,.0f} instructions per solve, "
          f"{solve / max(iters, 1):,.0f} per iteration")
print(f"outside Clarabel: {(total - solve) / ticks:,.0f} instructions per tick")
print("largest inclusive costs (instructions per tick):")
for ir, name in rows[:60]:
    if ir < total and not name.startswith(("std::", "tick_trace::", "core::ops")):
        print(f"  {ir / ticks:>10,.0f}  {name[:110]}")
PY
