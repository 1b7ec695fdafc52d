"""Campaigns end to end on the tiny family (1.5 s episodes): a 20-episode run and its report, the Ray
backend on a local 2-CPU cluster giving the same rows as the local pool, a campaign killed halfway that
resumes to the same rows as an uninterrupted one, `report --check` exiting 1, and the statistics
against independent oracles."""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from nscbf.campaign import stats
from nscbf.campaign.episodes import comparable
from nscbf.campaign.store import read
from nscbf.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "tiny_family.toml"
EPISODES = 20


def _by_key(rows: list[dict]) -> dict[tuple[int, str], dict]:
    return {(r["index"], r["variant"]): comparable(r) for r in rows}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("campaign") / "tiny"
    assert main(["campaign", "run", str(TINY), "--episodes", str(EPISODES), "--workers", "2", "--out", str(out),
                 "--quiet"]) == 0
    return out


def test_campaign_runs_end_to_end_and_its_report_renders(campaign: Path, capsys: pytest.CaptureFixture[str]) -> None:
    meta, rows = read(campaign)
    assert sorted((r["index"], r["variant"]) for r in rows) == sorted(
        (i, v) for i in range(EPISODES) for v in ("ns_qp", "no_qp"))
    assert all(r["error"] is None and r["steps"] == 1500 for r in rows)
    assert meta["family"] == "tiny" and meta["family_sha256"]
    # a row carries the sampled parameters and the runner's metrics of that very episode
    from nscbf.campaign import family as fam
    from nscbf.runner import run_episode

    smp = fam.sample(fam.load(TINY), 7)
    row = next(r for r in rows if r["index"] == 7 and r["variant"] == "ns_qp")
    assert row["param.head.radius"] == smp.scenario.head.radius
    direct = run_episode(smp.scenario, "ns_qp", None, progress=False, record=False).metrics
    for key in ("h_min", "d_min_m", "contacts", "qp_infeasible_ticks", "k_n_final_ratio", "tank_min"):
        assert row[key] == direct[key], key
    assert 0.0 < row["main_task_deviation_m"] < 0.1  # against no_qp, which ran beside it
    assert all(r["main_task_deviation_m"] == 0.0 for r in rows if r["variant"] == "no_qp")

    assert main(["campaign", "report", str(campaign)]) == 0
    summary = (campaign / "summary.md").read_text()
    for png in ("rates.png", "distributions.png", "paired.png"):
        assert (campaign / png).stat().st_size > 10_000
    n_neg = sum(1 for r in rows if r["variant"] == "ns_qp" and r["h_min"] < 0)
    lo, hi = stats.wilson(n_neg, EPISODES)
    assert f"{n_neg}/{EPISODES} = {100 * n_neg / EPISODES:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]" in summary
    worst = min((r for r in rows if r["variant"] == "ns_qp"), key=lambda r: r["h_min"])
    assert f"nscbf campaign replay {campaign} --index {worst['index']} --variant ns_qp" in summary

    # the replay command records exactly the episode of that row
    rec = campaign / "rec"
    assert main(["campaign", "replay", str(campaign), "--index", str(worst["index"]), "--variant", "ns_qp",
                 "--out", str(rec)]) == 0
    from nscbf.recording import read_recording

    assert read_recording(next(rec.glob("*.mcap"))).metadata["scenario"]["name"] == worst["episode"]
    replayed = __import__("json").loads(next(rec.glob("*.metrics.json")).read_text())
    assert replayed["h_min"] == worst["h_min"] and replayed["d_min_m"] == worst["d_min_m"]
    # --record worst:1 records every variant of that same episode
    from nscbf.campaign.engine import record_worst

    lowest = min(rows, key=lambda r: r["h_min"])  # of any variant
    paths = record_worst(campaign, 1, progress=False)
    assert sorted(p.name for p in paths) == sorted(f"{lowest['episode']}-{v}.mcap" for v in ("no_qp", "ns_qp"))
    assert all(p.parent == campaign / "recordings" for p in paths)


def test_ray_local_cluster_gives_the_same_rows_as_the_local_pool(campaign: Path, tmp_path: Path) -> None:
    out = tmp_path / "ray"
    assert main(["campaign", "run", str(TINY), "--episodes", "6", "--ray", "local", "--ray-cpus", "2",
                 "--out", str(out), "--quiet"]) == 0
    _, ray_rows = read(out)
    _, local_rows = read(campaign)
    local = {k: v for k, v in _by_key(local_rows).items() if k[0] < 6}
    assert _by_key(ray_rows) == local  # value for value, every column but wall-clock time


def test_killed_campaign_resumes_to_the_same_rows(campaign: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    # the store writes its first rows at once, so the kill below comes after the first row and (at ~0.1 s per
    # row, polled every 0.2 s) long before the 40th
    cmd = [sys.executable, "-m", "nscbf", "campaign", "run", str(TINY), "--episodes", str(EPISODES), "--workers", "1",
           "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "results.parquet").exists():  # the first flush: the first rows, not all
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the campaign and its worker, without a chance to clean up
        proc.wait()
    _, partial = read(out)
    assert 0 < len(partial) < 2 * EPISODES
    # resuming runs only what is missing (and an interrupted resume stops cleanly on SIGTERM)
    res = subprocess.run(cmd[:-1], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    left = EPISODES - len(partial) // 2
    assert f"({left} of {left} episodes run now" in res.stdout
    _, resumed = read(out)
    reference = _by_key(read(campaign)[1])
    assert _by_key(resumed) == reference


def test_sigterm_stops_a_campaign_cleanly(tmp_path: Path) -> None:
    out = tmp_path / "term"
    proc = subprocess.Popen([sys.executable, "-m", "nscbf", "campaign", "run", str(TINY), "--episodes", "50",
                             "--workers", "1", "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "results.parquet").exists():  # rows have come in (the first flush)
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "run the same command to resume" in stderr
    _, rows = read(out)
    n = int(re.search(r"^(\d+) rows", stdout).group(1))
    assert n == len(rows) and 0 < n < 100 and n % 2 == 0  # whole episodes only


def test_report_check_exits_1_when_a_rate_exceeds_its_threshold(campaign: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    copy = tmp_path / "c"
    shutil.copytree(campaign, copy)
    family = copy / "family.toml"
    base = family.read_text()
    _, rows = read(copy)
    rate = sum(1 for r in rows if r["variant"] == "ns_qp" and r["h_min"] < 0) / EPISODES
    assert 0 < rate
    family.write_text(base + f'\n[expect.ns_qp]\nfailed = "== 0"\nh_min_negative = "<= {rate}"\n')
    assert main(["campaign", "report", str(copy), "--check"]) == 0
    family.write_text(base + f'\n[expect.ns_qp]\nfailed = "== 0"\nh_min_negative = "< {rate}"\n')
    capsys.readouterr()
    assert main(["campaign", "report", str(copy), "--check"]) == 1
    out = capsys.readouterr().out
    assert re.search(r"ns_qp\s+h_min_negative\s+< [\d.]+\s+\S+ \(\d+/20\).*FAIL", out), out
    assert "1 passed, 1 failed" in out


def test_bad_campaign_arguments_exit_2_and_write_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x"
    for args in (["--episodes", "0"], ["--episodes", "2", "--variants", "ns_qp,fast"],
                 ["--episodes", "2", "--record", "worst:0"], ["--episodes", "2", "--workers", "0"]):
        assert main(["campaign", "run", str(TINY), "--out", str(out), *args]) == 2
        assert not out.exists()
    other = tmp_path / "other.toml"
    other.write_text(TINY.read_text().replace("seed = 11", "seed = 12").replace("../../models", str(ROOT / "models")))
    (out / "results.parquet").parent.mkdir()
    shutil.copy(TINY, out / "family.toml")
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"index": [0]}).replace_schema_metadata({b"nscbf.campaign": b'{"family_sha256": "x"}'}),
                   out / "results.parquet")
    assert main(["campaign", "run", str(other), "--episodes", "1", "--out", str(out), "--quiet"]) == 2
    assert "holds a campaign of another family file" in capsys.readouterr().err
    assert main(["campaign", "report", str(tmp_path / "none")]) == 2


def test_wilson_interval_against_the_score_test_it_inverts() -> None:
    z = 1.959963984540054
    assert stats.wilson(0, 10) == (0.0, pytest.approx(z * z / (10 + z * z)))  # closed form at k = 0
    assert stats.wilson(5, 10) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    for k, n in ((1, 7), (13, 40), (999, 1000), (250, 1000)):
        # the bounds are the roots of (k/n - p)^2 = z^2 p (1 - p) / n (the score test's acceptance edge)
        ph = k / n
        roots = sorted(np.roots([1 + z * z / n, -(2 * ph + z * z / n), ph * ph]).real)
        assert stats.wilson(k, n) == pytest.approx(tuple(roots), abs=1e-12)
    assert stats.wilson(0, 0) == (0.0, 1.0)


def test_sign_test_against_exact_enumeration() -> None:
    assert stats.sign_test(9, 1) == pytest.approx(2 * 11 / 1024)
    assert stats.sign_test(5, 5) == 1.0 and stats.sign_test(0, 0) == 1.0
    n = 12
    for b in range(n + 1):  # P(|B - n/2| >= |b - n/2|) under B ~ Binomial(n, 1/2), by enumeration
        want = sum(math.comb(n, i) for i in range(n + 1) if abs(i - n / 2) >= abs(b - n / 2)) / 2**n
        assert stats.sign_test(b, n - b) == pytest.approx(min(1.0, want))


def test_paired_counts_and_rates() -> None:
    def row(i: int, v: str, h: float, d: float, **kw: float) -> dict:
        base = {"index": i, "variant": v, "h_min": h, "d_min_m": d, "contacts": 0, "qd_limit_ratio_max": 0.5,
                "tip_speed_max_m_s": 0.5, "k_n_final_ratio": 1.0, "qp_infeasible_ticks": 0, "error": None}
        return {**base, **kw}

    rows = [row(0, "no_qp", 0.5, 0.30), row(0, "ns_qp", 0.6, 0.31),                   # better on both
            row(1, "no_qp", 0.5, 0.30), row(1, "ns_qp", 0.3, 0.295),                  # worse on both
            row(2, "no_qp", 0.5, 0.30), row(2, "ns_qp", 0.505, 0.3, k_n_final_ratio=0.5),  # same, unrestored
            row(3, "no_qp", -0.1, 0.2), row(3, "ns_qp", -0.3, 0.25, contacts=3),      # h worse, D better
            row(4, "no_qp", 0.1, 0.2, error="boom"), row(4, "ns_qp", 0.1, 0.2),       # no pair
            # recovery: released 3 s before the end and restored 2.5 s later (late); released 1 s before
            # the end and never restored (not counted: no time to); released early and restored in 1 s
            row(5, "ns_qp", 0.5, 0.3, duration_s=10.0, stiffness_release_t=7.0, stiffness_restore_s=2.5),
            row(6, "ns_qp", 0.5, 0.3, duration_s=10.0, stiffness_release_t=9.0, stiffness_restore_s=None),
            row(7, "ns_qp", 0.5, 0.3, duration_s=10.0, stiffness_release_t=2.0, stiffness_restore_s=1.0)]
    pc = stats.paired_counts(rows)
    assert pc["n"] == 4 and pc["worse_both"] == 1
    assert pc["h_min"] == {"better": 1, "worse": 2, "same": 1, "p": stats.sign_test(1, 2)}
    assert (pc["d_min_m"]["better"], pc["d_min_m"]["worse"], pc["d_min_m"]["same"]) == (2, 1, 1)
    r = stats.rates(rows, "ns_qp")
    assert r["h_min_negative"] == (1, 8) and r["contact"] == (1, 8) and r["stiffness_unrestored"] == (1, 8)
    assert r["stiffness_restore_late"] == (1, 8)
    assert r["worse_than_no_qp"] == (1, 4)
    assert stats.rates(rows, "no_qp")["failed"] == (1, 5)
