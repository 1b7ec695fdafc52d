"""Memory of long episodes: the peak resident memory (max RSS) of `nscbf run`, `nscbf run --variant all`
and `nscbf report` (of the one recording of the first, and of the three of the second), each in its own
process, for one scenario at two durations (default join_boxes stretched to 60 s and 600 s: the people and
the task hold their last waypoint), and the ratio of the long to the short run. Issue 10's target is a
ratio <= 1.2 for each: memory that does not grow with the episode. Nothing here is a pass/fail test;
docs/performance.md quotes the output.

    python -m nscbf.membench [SCENARIO] [--short 60] [--long 600]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import tomli_w

#: issue 10: a long episode's max RSS at most this times a short one's
MEMORY_TARGET = 1.2


def _cut(value: Any, duration: float) -> Any:
    """Every timed entry (a table with a key t) after `duration` dropped, at any depth."""
    if isinstance(value, dict):
        return {k: _cut(v, duration) for k, v in value.items()}
    if isinstance(value, list):
        return [_cut(v, duration) for v in value if not (isinstance(v, dict) and v.get("t", 0.0) > duration)]
    return value


def stretched(scenario: Path, duration: float, folder: Path) -> Path:
    """The scenario with [scenario].duration set, cut to it (waypoints and key frames after it dropped)
    or held after its last ones, its URDF path made absolute, written into folder."""
    doc = _cut(tomllib.loads(scenario.read_text()), duration)
    doc["scenario"]["duration"] = duration
    doc["robot"]["urdf"] = str((scenario.parent / doc["robot"]["urdf"]).resolve())
    path = folder / f"{scenario.stem}-{duration:g}s.toml"
    path.write_bytes(tomli_w.dumps(doc).encode())
    return path


def max_rss_mb(argv: list[str]) -> float:
    """Runs `python -m nscbf ARGV` and returns its max RSS (MB); raises if it fails."""
    proc = subprocess.Popen([sys.executable, "-m", "nscbf", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode != 0:
        raise RuntimeError(f"nscbf {' '.join(argv)} exited {proc.returncode}: {err.strip()}")
    return usage.ru_maxrss / 1024  # Linux reports KiB


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nscbf.membench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default="scenarios/join_boxes.toml", type=Path)
    p.add_argument("--short", type=float, default=60.0, help="the short episode's duration (s, default 60)")
    p.add_argument("--long", type=float, default=600.0, help="the long episode's duration (s, default 600)")
    args = p.parse_args(argv)
    if not 0 < args.short < args.long:
        p.error("need 0 < --short < --long")
    durations = (args.short, args.long)
    rows: dict[str, list[float]] = {name: [] for name in (
        "run", "run --variant all", "report (1 recording)", "report (3 recordings)")}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for duration in durations:
            sc = str(stretched(args.scenario, duration, folder))
            one, three = folder / f"one-{duration:g}", folder / f"three-{duration:g}"
            rows["run"].append(max_rss_mb(["run", sc, "--out", str(one), "--quiet"]))
            rows["run --variant all"].append(max_rss_mb(["run", sc, "--variant", "all", "--out", str(three),
                                                         "--quiet"]))
            rows["report (1 recording)"].append(max_rss_mb(["report", str(one), "--out", str(one / "report")]))
            rows["report (3 recordings)"].append(max_rss_mb(["report", str(three), "--out",
                                                             str(three / "report")]))
    print(f"scenario {args.scenario.stem}: max RSS of each command in its own process (MB)")
    print(f"{'command':<24} {'short':>12} {'long':>12} {'ratio':>7}  target: ratio <= {MEMORY_TARGET}")
    short, long = durations
    for name, (a, b) in rows.items():
        ratio = b / a
        verdict = "met" if ratio <= MEMORY_TARGET else "NOT met"
        print(f"{name:<24} {a:>5.0f} ({short:g} s) {b:>5.0f} ({long:g} s) {ratio:>6.2f}  {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
