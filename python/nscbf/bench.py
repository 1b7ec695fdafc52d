"""Episode benchmark: simulated ticks per wall second of each variant, as a ratio against the bare plant
measured in the same run (MuJoCo stepping the same scene with gravity-compensating torques, no
controller, no recording, no ground truth). Ratios, not absolute times, are what stays comparable
between machines and runs; nothing here is a pass/fail test.

    python -m nscbf.bench [SCENARIO] [--repeat N]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from nscbf import scenario as scn
from nscbf.runner import make_plant, run_episode


def bare_plant_ticks_per_s(sc: scn.Scenario) -> float:
    """The baseline: the episode's plant stepped for the same number of ticks under gravity compensation."""
    model = scn.load_model(sc)
    plant = make_plant(sc, model)
    head = np.asarray(sc.head.waypoints[0].position, dtype=float)
    plant.reset(np.asarray(sc.robot.q0, dtype=float), head, np.zeros(3))
    zero = np.zeros(3)
    n = sc.steps
    t0 = time.perf_counter()
    for _ in range(n):
        plant.begin_tick(head, zero)
        plant.step(np.asarray(model.gravity(plant.q)))
    return n / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nscbf.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default="scenarios/join_boxes.toml")
    p.add_argument("--repeat", type=int, default=3, help="runs of each measurement; the best is kept")
    args = p.parse_args(argv)
    sc = scn.load(args.scenario)
    base = max(bare_plant_ticks_per_s(sc) for _ in range(args.repeat))
    rows = [("bare plant (baseline)", base)]
    with tempfile.TemporaryDirectory() as tmp:
        for variant in scn.VARIANTS:
            best = 0.0
            for _ in range(args.repeat):
                res = run_episode(sc, variant, Path(tmp), progress=False)
                best = max(best, res.metrics["steps"] / res.metrics["wall_s"])
            rows.append((f"episode {variant} (controller + truth + recording)", best))
    print(f"scenario {sc.name}: {sc.steps} ticks, best of {args.repeat}")
    print(f"{'what':<52} {'ticks/s':>10} {'vs baseline':>12}")
    for name, rate in rows:
        print(f"{name:<52} {rate:>10.0f} {rate / base:>11.3f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
