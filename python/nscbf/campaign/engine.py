"""`nscbf campaign run` and `replay`: plans the missing (index, variant) rows of a campaign, runs them on
a backend with a progress bar, stores them as they come, and records episodes on request."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

from tqdm import tqdm

import nscbf
from nscbf import scenario as scn
from nscbf.campaign import backends
from nscbf.campaign import family as fam
from nscbf.campaign.episodes import run_index
from nscbf.campaign.store import FAMILY_COPY, Store, read
from nscbf.errors import ScenarioError
from nscbf.runner import run_episode

RECORDINGS = "recordings"


def parse_variants(text: str) -> tuple[str, ...]:
    vs = tuple(v.strip() for v in text.split(",") if v.strip())
    bad = [v for v in vs if v not in scn.VARIANTS]
    if not vs or bad:
        raise ScenarioError(f"--variants: {', '.join(bad) or 'empty'}: choose from {', '.join(scn.VARIANTS)} "
                            "(comma-separated)")
    return tuple(dict.fromkeys(vs))


def parse_record(text: str | None) -> tuple[str, int]:
    """None -> ("none", 0); "all" -> ("all", 0); "worst:K" -> ("worst", K)."""
    if text is None or text == "none":
        return "none", 0
    if text == "all":
        return "all", 0
    if text.startswith("worst:") and text[6:].isdigit() and int(text[6:]) > 0:
        return "worst", int(text[6:])
    raise ScenarioError(f"--record: {text!r}: expected none, all or worst:K with K >= 1")


def git_commit() -> str | None:
    """The commit of the checkout this package runs from (recorded with the results), if it is one."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                             text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=Path(__file__).parent,
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM stops a campaign like Ctrl-C: the rows so far are flushed and the command can resume."""
    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def run_campaign(family_path: str | Path, episodes: int, variants: Sequence[str], out_dir: str | Path, *,
                 workers: int | None = None, ray: str | None = None, record: str | None = None,
                 progress: bool = True) -> dict[str, Any]:
    """Runs the missing rows of episodes 0 .. episodes-1; returns a summary {ran, total, failed, interrupted,
    wall_s}. Bad input raises ScenarioError before anything is written."""
    family = fam.load(family_path)
    if episodes < 1:
        raise ScenarioError(f"--episodes: must be >= 1, got {episodes}")
    if workers is not None and workers < 1:
        raise ScenarioError(f"--workers: must be >= 1, got {workers}")
    record_mode, record_k = parse_record(record)
    out = Path(out_dir)
    meta = {"family": family.name, "family_path": str(Path(family_path).resolve()), "family_seed": family.seed,
            "nscbf": nscbf.__version__, "commit": git_commit()}
    store = Store.open(out, family.text, family.sha256, meta)
    done = store.done()
    todo = [(i, tuple(v for v in variants if (i, v) not in done)) for i in range(episodes)]
    todo = [(i, vs) for i, vs in todo if vs]
    record_dir = str((out / RECORDINGS).resolve()) if record_mode == "all" else None
    # no_qp runs beside the others whenever the campaign has it, for their main-task deviation
    tasks = [(family.text, str(family.path.resolve()), i,
              tuple(variants) if "no_qp" in variants and "no_qp" not in vs else vs, record_dir, vs)
             for i, vs in todo]
    n_workers = workers or os.cpu_count() or 1
    results = (backends.ray_cluster(run_index, tasks, ray, workers) if ray
               else backends.local(run_index, tasks, n_workers))
    bar = tqdm(total=len(tasks), unit="episode", desc=f"campaign {family.name}", disable=not progress,
               smoothing=0.1, mininterval=1.0)
    failed = ran = 0
    interrupted = False
    t0 = time.perf_counter()
    with sigterm_as_interrupt():
        try:
            for rows in results:
                store.add(rows)
                failed += sum(1 for r in rows if r.get("error"))
                ran += 1
                bar.update(1)
                bar.set_postfix(failed=failed, refresh=False)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if hasattr(results, "close"):
                try:
                    results.close()
                except KeyboardInterrupt:
                    interrupted = True
            bar.close()
            store.flush()
    wall = time.perf_counter() - t0
    if not interrupted and record_mode == "worst":
        record_worst(out, record_k, progress=progress)
    return {"ran": ran, "total": len(tasks), "failed": failed, "interrupted": interrupted, "wall_s": wall,
            "rows": len(store.rows), "path": store.path}


def load_campaign_family(out_dir: Path) -> fam.Family:
    """The family a campaign folder was run with: the text of its copy in DIR (so that episodes sample
    as they ran), with relative paths (robot.urdf) anchored where the family file was when it ran, or,
    for a folder moved to another checkout, at ./scenarios/families/<same name>."""
    meta, _ = read(out_dir)
    copy = out_dir / FAMILY_COPY
    try:
        text = copy.read_text(encoding="utf-8")
    except OSError as e:
        raise ScenarioError(f"{copy}: cannot read the campaign's family: {e.strerror or e}") from None
    ran_at = Path(meta.get("family_path") or copy)
    for anchor in (ran_at, Path("scenarios") / "families" / ran_at.name):
        if anchor.is_file():
            return fam.loads(text, anchor)
    raise ScenarioError(f"{copy}: neither the family file it was run with ({ran_at}) nor "
                        f"scenarios/families/{ran_at.name} is there to anchor its relative paths")


def replay(out_dir: str | Path, index: int, variant: str, rec_dir: str | Path, progress: bool = True) -> Any:
    """Records episode `index` of a campaign for one variant: REC/<family>-<index>-<variant>.mcap and its
    metrics file (the same metrics as the campaign's row, but no main-task deviation: that needs no_qp)."""
    if variant not in scn.VARIANTS:
        raise ScenarioError(f"--variant: unknown variant {variant!r} (choose from {', '.join(scn.VARIANTS)})")
    family = load_campaign_family(Path(out_dir))
    smp = fam.sample(family, index)
    return run_episode(smp.scenario, variant, Path(rec_dir), progress=progress,
                       stem=f"{smp.scenario.name}-{variant}")


def worst_indices(rows: Sequence[dict[str, Any]], k: int) -> list[int]:
    """The k episodes with the lowest h_min of any variant, worst first."""
    worst: dict[int, float] = {}
    for r in rows:
        if r.get("h_min") is not None and not r.get("error"):
            worst[r["index"]] = min(worst.get(r["index"], float("inf")), r["h_min"])
    return sorted(worst, key=lambda i: worst[i])[:k]


def record_worst(out_dir: Path, k: int, progress: bool = True) -> list[Path]:
    """Records every variant of the k worst episodes into DIR/recordings."""
    _, rows = read(out_dir)
    variants = sorted({r["variant"] for r in rows})
    paths = []
    for i in worst_indices(rows, k):
        for v in variants:
            res = replay(out_dir, i, v, out_dir / RECORDINGS, progress=False)
            paths.append(res.mcap_path)
            if progress:
                print(f"recorded {res.mcap_path}")
    return paths
