"""One campaign task: episode i of a family, every requested variant, metrics only (the runner with
record=False), flattened into result rows. The same function runs in a local worker process and in a
Ray task, so the rows of both backends are the same values."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any, Sequence

from nscbf.campaign import family as fam
from nscbf.check import derived
from nscbf.errors import NscbfError
from nscbf.runner import ALL_ORDER, run_variants

#: Row fields that depend on the machine and the moment, not on the episode: left out of comparisons.
WALL_CLOCK_FIELDS = ("wall_s", "steps_per_wall_s")
#: Metrics that are lists: stored as JSON text in the table.
JSON_FIELDS = ("qp_active_intervals", "h_min_by_part", "d_min_m_by_part", "contact_list")
#: Metrics not stored per row (the same for every row; kept in the table's metadata instead).
DROPPED_FIELDS = ("links", "parts", "scenario_file", "scenario", "variant", "seed")


@functools.lru_cache(maxsize=4)
def _family(text: str, path: str) -> fam.Family:
    return fam.loads(text, Path(path))


def run_index(family_text: str, family_path: str, index: int, variants: Sequence[str],
              record_dir: str | None = None, emit: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Rows of episode `index` for each variant in `emit` (default: all of `variants`). no_qp runs first
    whenever it is among `variants`, so the others get their main-task deviation against it. A sampling
    or episode failure becomes rows with `error` set; this never raises for a bad episode."""
    family = _family(family_text, family_path)
    emit = tuple(emit if emit is not None else variants)
    base = {"index": index, "episode": fam.episode_name(family, index)}
    try:
        smp = fam.sample(family, index)
    except NscbfError as e:
        return [{**base, "variant": v, "error": f"sampling: {e}"} for v in emit]
    params = {f"param.{k}": v for k, v in smp.params.items()}
    params.update({f"reject.{k}": v for k, v in smp.rejections.items()})
    stem = (lambda v: f"{smp.scenario.name}-{v}") if record_dir else None
    try:
        results = run_variants(smp.scenario, [v for v in ALL_ORDER if v in variants], record_dir, progress=False,
                               stem=stem, record=record_dir is not None)
    except NscbfError as e:  # refused before it ran (runner.episode_parts), e.g. a singular start posture
        return [{**base, "variant": v, "episode_seed": smp.scenario.seed, **params, "error": f"episode: {e}"}
                for v in emit]
    rows = []
    for res in results:
        if res.variant not in emit:
            continue
        row = {**base, "variant": res.variant, "episode_seed": smp.scenario.seed, **params}
        for k, v in derived(res.metrics).items():
            if k in DROPPED_FIELDS:
                continue
            row[k] = json.dumps(v) if k in JSON_FIELDS else v
        row["error"] = res.error
        rows.append(row)
    return rows


def comparable(row: dict[str, Any]) -> dict[str, Any]:
    """A row without its wall-clock fields, NaN made comparable (for equality checks between backends)."""
    return {k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()
            if k not in WALL_CLOCK_FIELDS}
