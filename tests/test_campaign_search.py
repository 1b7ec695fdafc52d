"""The worst-case search on a synthetic family whose minimum is known: CMA-ES over the family's
continuous parameters reaches it with fewer evaluations than random sampling (the objective is a
pluggable function of the sampled parameters, so no MuJoCo runs here)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from nscbf.campaign import family as fam
from nscbf.campaign.search import Metric, best_so_far, search, write_search
from nscbf.errors import ScenarioError

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "tiny_family.toml"

RANGES = {"controller.nullspace_stiffness": (1.0, 20.0), "controller.nullspace_damping": (1.0, 40.0),
          "head.radius": (0.10, 0.20), "head.contact_radius": (0.05, 0.10)}
TARGET = {"controller.nullspace_stiffness": 7.0, "controller.nullspace_damping": 31.0, "head.radius": 0.13,
          "head.contact_radius": 0.062}


def synthetic_family() -> fam.Family:
    text = TINY.read_text()
    text = text[: text.index("[params]")]  # the base only: no generators
    text += "[params]\n" + "".join(f'"{k}" = {{ uniform = [{lo}, {hi}] }}\n' for k, (lo, hi) in RANGES.items())
    return fam.loads(text, TINY)


def distance_to_target(smp: fam.Sample) -> float:
    """Squared distance to the known minimum, each parameter scaled to its range: 0 exactly there."""
    return sum(((smp.params[k] - TARGET[k]) / (hi - lo)) ** 2 for k, (lo, hi) in RANGES.items())


def test_cma_finds_the_known_minimum_with_fewer_evaluations_than_random_sampling(tmp_path: Path) -> None:
    family = synthetic_family()
    budget = 300
    res = search(family, budget, Metric.parse("ns_qp.h_min"), objective=distance_to_target, seed=3)
    assert sorted(res["dimensions"]) == sorted(RANGES)
    cma_curve, random_curve = best_so_far(res["search"]), best_so_far(res["random"])
    assert cma_curve[-1] < 1e-4  # at the minimum (to 1 % of each range)
    best = min(res["search"], key=lambda e: e["value"])
    for k, (lo, hi) in RANGES.items():
        assert abs(best["params"][k] - TARGET[k]) < 0.01 * (hi - lo)
    # random sampling after the whole budget is worse than the search after a third of it
    assert random_curve[-1] > 1e-3
    assert int(np.argmax(cma_curve < random_curve[-1])) < budget // 3
    # its worst case is an ordinary scenario with those parameters
    write_search(tmp_path, family, res)
    from nscbf import scenario as scn

    sc = scn.load(tmp_path / "worst-search.toml")
    assert sc.controller["nullspace_stiffness"] == pytest.approx(best["params"]["controller.nullspace_stiffness"])
    assert (tmp_path / "search.png").stat().st_size > 10_000
    assert "CMA-ES" in (tmp_path / "search.md").read_text()


def test_the_search_keeps_the_reference_episodes_discrete_draws() -> None:
    """Only continuous draws are steered: with every u fixed to 0.5 the discrete draws (link, side, how
    many approaches and waypoints, start posture) are the reference episode's, the continuous ones the
    distributions' medians."""
    f = fam.load(ROOT / "scenarios" / "families" / "assembly_cell.toml")
    checked = 0
    for i in range(12):
        ref = fam.sample(f, i)
        try:
            steered = fam.sample(f, i, {k: 0.5 for k in ref.continuous})
        except ScenarioError:
            continue
        for k in ("head.approaches", "task.waypoints"):  # drawn once, before any retry
            assert steered.params[k] == ref.params[k]
        if ref.rejections["head"] or steered.rejections["head"]:
            continue  # a retry draws afresh (unsteered): nothing more to compare
        for k in ("head.a[0].link", "head.a[0].side"):
            assert steered.params[k] == ref.params[k]
        assert steered.params["head.a[0].peak_speed"] == pytest.approx(0.7)  # median of [0.2, 1.2]
        assert ref.params["head.a[0].peak_speed"] != pytest.approx(0.7)
        checked += 1
    assert checked >= 1


def test_metric_names() -> None:
    assert Metric.parse("gap.h_min").variants == ("no_qp", "ns_qp")
    for bad in ("h_min", "fast.h_min", "ns_qp."):
        with pytest.raises(ScenarioError, match="--minimize"):
            Metric.parse(bad)
    assert math.isinf(best_so_far([{"value": math.nan}])[0])
