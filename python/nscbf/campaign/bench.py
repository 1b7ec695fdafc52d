"""Campaign throughput: episodes per hour of a family on 1 local worker, K local workers and Ray local,
each measured in the same run on the same episodes (fresh folders), with the ratio against 1 worker.
The machine's load average and the local workers' CPU seconds per episode are printed beside them: on
a shared machine the wall-clock numbers move with the others' load, the CPU time much less. Not a test.

    python -m nscbf.campaign.bench [FAMILY] [--episodes N] [--workers K] [--variants ns_qp,no_qp]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

from nscbf.campaign.engine import parse_variants, run_campaign


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nscbf.campaign.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("family", nargs="?", default="scenarios/families/assembly_cell.toml")
    p.add_argument("--episodes", type=int, default=40, help="episodes per configuration (default 40)")
    p.add_argument("--workers", type=int, default=2, help="the parallel configurations' workers (default 2)")
    p.add_argument("--variants", default="ns_qp,no_qp")
    p.add_argument("--skip-ray", action="store_true")
    args = p.parse_args(argv)
    variants = parse_variants(args.variants)
    configs = [("local, 1 worker", {"workers": 1}), (f"local, {args.workers} workers", {"workers": args.workers})]
    if not args.skip_ray:
        configs.append((f"ray local, {args.workers} CPUs", {"ray": "local", "workers": args.workers}))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, kw) in enumerate(configs):
            load0 = os.getloadavg()[0]
            cpu0 = _children_cpu()
            t0 = time.perf_counter()
            res = run_campaign(args.family, args.episodes, variants, Path(tmp) / str(i), progress=False, **kw)
            wall = time.perf_counter() - t0  # includes pool or Ray start-up, as a user sees it
            # CPU of the local pool's workers (Ray's workers are not our children: not counted)
            cpu = (_children_cpu() - cpu0) / args.episodes if "ray" not in kw else None
            rows.append((name, wall, args.episodes / wall * 3600, load0, res["failed"], cpu))
    print(f"family {args.family}: {args.episodes} episodes x {len(variants)} variants ({', '.join(variants)}) "
          f"per configuration, {os.cpu_count()} cores")
    print(f"{'configuration':<26} {'wall s':>8} {'episodes/h':>11} {'vs 1 worker':>12} {'load avg':>9} {'failed':>7} "
          f"{'CPU s/episode':>14}")
    for name, wall, rate, load, failed, cpu in rows:
        print(f"{name:<26} {wall:>8.1f} {rate:>11.0f} {rate / rows[0][2]:>11.2f}x {load:>9.2f} {failed:>7} "
              f"{'-' if cpu is None else f'{cpu:.2f}':>14}")
    return 0


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


if __name__ == "__main__":
    sys.exit(main())
