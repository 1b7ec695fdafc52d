"""A campaign's results over a grid of two drawn parameters (e.g. sensor latency x position noise):
per cell, the episodes, the h_min < 0 rate with its 95 % Wilson interval, and the median and worst
h_min. docs/faults.md is this module's output for the sensing_faults family:

    python -m nscbf.campaign.grid DIR --rows sensor.latency_s --cols sensor.position_noise_m [--variant ns_qp]

prints the markdown tables (the parameters as `[params]` keys; their values are the cells).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from nscbf.campaign import store
from nscbf.campaign.stats import ok_rows, wilson


def cells(rows: Sequence[dict[str, Any]], variant: str, row_key: str, col_key: str) -> dict[tuple[Any, Any], list[float]]:
    """h_min of every error-free episode of `variant`, by (row value, column value)."""
    out: dict[tuple[Any, Any], list[float]] = {}
    for r in ok_rows(rows, variant):
        out.setdefault((r[f"param.{row_key}"], r[f"param.{col_key}"]), []).append(float(r["h_min"]))
    return out


def tables(rows: Sequence[dict[str, Any]], variant: str, row_key: str, col_key: str) -> str:
    grid = cells(rows, variant, row_key, col_key)
    rv = sorted({k[0] for k in grid})
    cv = sorted({k[1] for k in grid})
    head = f"| {row_key} \\ {col_key} | " + " | ".join(f"{c:g}" for c in cv) + " |"
    rule = "|---|" + "---|" * len(cv)

    def table(cell) -> list[str]:
        return [head, rule] + [f"| {r:g} | " + " | ".join(cell(grid.get((r, c), [])) for c in cv) + " |" for r in rv]

    def rate(h: list[float]) -> str:
        if not h:
            return "-"
        k = sum(x < 0 for x in h)
        lo, hi = wilson(k, len(h))
        return f"{k}/{len(h)} ({lo:.2f}-{hi:.2f})"

    def spread(h: list[float]) -> str:
        return "-" if not h else f"{np.median(h):.3f} / {min(h):.3f}"

    n = sum(len(h) for h in grid.values())
    return "\n".join([
        f"{variant}, {n} episodes. Violation rate (true h_min < 0: episodes, 95 % Wilson interval):", "",
        *table(rate), "", "h_min, median / worst (m/s):", "", *table(spread)])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nscbf.campaign.grid", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", type=Path, help="a campaign folder (results.parquet)")
    p.add_argument("--rows", required=True, help="[params] key of the rows, e.g. sensor.latency_s")
    p.add_argument("--cols", required=True, help="[params] key of the columns, e.g. sensor.position_noise_m")
    p.add_argument("--variant", default="ns_qp")
    args = p.parse_args(argv)
    try:
        _, rows = store.read(args.dir)
    except (OSError, ValueError) as e:
        print(f"nscbf.campaign.grid: error: {args.dir}: {e}", file=sys.stderr)
        return 2
    missing = [k for k in (args.rows, args.cols) if rows and f"param.{k}" not in rows[0]]
    if missing:
        print(f"nscbf.campaign.grid: error: {args.dir}: no parameter {', '.join(missing)} in the results",
              file=sys.stderr)
        return 2
    print(tables(rows, args.variant, args.rows, args.cols))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
