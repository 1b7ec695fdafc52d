"""Family files: deterministic sampling, every sampled episode an ordinary valid scenario, generators
that do what they say (checked with the model), and bad family files reported as FILE: KEY (exit 2)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import nscbf
from nscbf import scenario as scn
from nscbf.campaign import family as fam
from nscbf.campaign.family import Dist
from nscbf.cli import main
from nscbf.errors import ScenarioError

ROOT = Path(__file__).resolve().parents[1]
ASSEMBLY = ROOT / "scenarios" / "families" / "assembly_cell.toml"
TINY = ROOT / "tests" / "data" / "tiny_family.toml"


@pytest.fixture(scope="module")
def assembly() -> fam.Family:
    return fam.load(ASSEMBLY)


def test_sampling_is_deterministic_and_depends_on_seed_and_index(assembly: fam.Family) -> None:
    a = [fam.sample(assembly, i).toml() for i in range(5)]
    assert a == [fam.sample(assembly, i).toml() for i in range(5)]
    assert len(set(a)) == 5  # the index matters
    # episode 3 alone, in a fresh process, after nothing else was sampled: no hidden state
    code = ("from nscbf.campaign import family as f; import sys; "
            f"sys.stdout.write(f.sample(f.load({str(ASSEMBLY)!r}), 3).toml())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out == a[3]
    other = fam.loads(assembly.text.replace("seed = 2026", "seed = 2027"), ASSEMBLY)
    assert fam.sample(other, 3).toml() != a[3]


def test_every_sampled_episode_is_a_valid_scenario_file(assembly: fam.Family, tmp_path: Path) -> None:
    model = nscbf.RobotModel.from_urdf(str(ROOT / "models" / "panda.urdf"), tip="panda_hand_tcp")
    q_min, q_max = np.asarray(model.q_min), np.asarray(model.q_max)
    for i in range(30):
        smp = fam.sample(assembly, i)
        path = tmp_path / f"ep{i}.toml"
        path.write_text(smp.toml(urdf_relative_to=tmp_path))
        sc = scn.load(path)  # the ordinary scenario loader accepts the printed file
        scn.check_against_model(sc, model)
        for v in scn.VARIANTS:
            scn.make_controller(sc, model, v)
        q0 = np.asarray(sc.robot.q0)
        assert np.all(q0 >= q_min + 0.1 - 1e-12) and np.all(q0 <= q_max - 0.1 + 1e-12)  # margin
        # the task: tool down, inside the work box, reachable (the controller's own IK reaches each pose)
        q = q0
        for w in sc.task:  # chained from the start posture, as the robot will go
            assert 0.35 <= w.position[0] <= 0.65 and -0.25 <= w.position[1] <= 0.25 and 0.15 <= w.position[2] <= 0.40
            pose = np.eye(4)
            pose[:3, :3] = fam._rpy_matrix((math.pi, 0.0, 0.0))
            pose[:3, 3] = w.position
            q = nscbf._native.solve_q_desired(model, pose, q)
            assert np.linalg.norm(np.asarray(model.pose(q))[:3, 3] - w.position) < 1e-3
        # the head: above the table, leaves by duration - leave_by, starts clear of the robot
        hw = sc.head.waypoints
        assert all(p.position[2] > sc.head.contact_radius for p in hw)
        assert hw[-1].t <= sc.duration - 2.0 + 1e-9
        d0 = np.asarray(nscbf.capsule_distances(model, q0, np.array([hw[0].position]))["d"])[:, 0]
        assert np.all(d0 > 0.2)
        assert smp.params["head.approaches"] in (1, 2)
        assert all(0.2 <= smp.params[f"head.a[{k}].peak_speed"] <= 1.2 for k in range(smp.params["head.approaches"]))


def test_head_approach_reaches_its_lean_point_at_the_sampled_speed(assembly: fam.Family) -> None:
    """The approach's closest point to the chosen link is D_s - lean_depth, and its peak speed is the
    sampled one (the minimum-jerk profile peaks at 1.875 travel / T)."""
    from nscbf.runner import head_trajectory

    model = nscbf.RobotModel.from_urdf(str(ROOT / "models" / "panda.urdf"), tip="panda_hand_tcp")
    caps = [c["link"] for c in model.capsules()]
    for i in range(8):
        smp = fam.sample(assembly, i)
        sc = smp.scenario
        ref = head_trajectory(sc).sample(np.arange(sc.steps) * sc.dt)
        d = np.asarray(nscbf.capsule_distances(model, np.asarray(sc.robot.q0), ref.position)["d"])
        link = caps.index(smp.params["head.a[0].link"])
        r = model.capsules()[link]["radius"]
        want = r + sc.head.radius - smp.params["head.a[0].lean_depth"]
        wp = np.array([w.position for w in sc.head.waypoints])
        d_wp = np.asarray(nscbf.capsule_distances(model, np.asarray(sc.robot.q0), wp)["d"])[link]
        lean = int(np.argmin(np.abs(d_wp - want)))
        assert abs(d_wp[lean] - want) < 1e-6  # a lean point at D_s - lean_depth from the link
        t_a, t_lean = sc.head.waypoints[lean - 1].t, sc.head.waypoints[lean].t
        speed = np.linalg.norm(ref.linear_velocity, axis=1)
        approach = (ref.t >= t_a) & (ref.t <= t_lean)
        assert speed[approach].max() == pytest.approx(smp.params["head.a[0].peak_speed"], rel=0.01)
        if smp.params["head.approaches"] == 1:
            assert d[link].min() == pytest.approx(want, abs=1e-3)  # and nothing closer on the way


def test_distributions_map_u_by_their_inverse_cdf() -> None:
    assert Dist("uniform", (2.0, 4.0)).value(0.25) == 2.5
    assert Dist("log_uniform", (1.0, 100.0)).value(0.5) == pytest.approx(10.0)
    assert Dist("normal", (1.0, 2.0)).value(0.5) == pytest.approx(1.0)
    assert Dist("normal", (1.0, 2.0)).value(0.8413447) == pytest.approx(3.0, abs=1e-5)
    assert Dist("normal", (0.0, 1.0), lo=0.0, hi=1.0).value(0.0) == pytest.approx(0.0, abs=1e-6)
    assert [Dist("choice", ("a", "b", "c")).value(u) for u in (0.0, 0.34, 0.999)] == ["a", "b", "c"]
    assert [Dist("integer", (1, 3)).value(u) for u in (0.0, 0.5, 0.9999)] == [1, 2, 3]
    rng = np.random.default_rng(0)
    xs = np.array([Dist("integer", (1, 3)).value(u) for u in rng.random(3000)])
    assert np.allclose(np.bincount(xs)[1:] / 3000, 1 / 3, atol=0.03)


def test_params_set_any_key_by_dotted_path(tmp_path: Path) -> None:
    text = TINY.read_text().replace('[params]\n', '[params]\n"scenario.duration" = { choice = [1.5, 2.0] }\n'
                                    '"controller.nullspace_stiffness" = { log_uniform = [1.0, 20.0] }\n')
    f = fam.loads(text, TINY)
    seen = set()
    for i in range(10):
        s = fam.sample(f, i)
        seen.add(s.scenario.duration)
        k = s.scenario.controller["nullspace_stiffness"]
        assert 1.0 <= k <= 20.0 and s.params["controller.nullspace_stiffness"] == k
        assert 0.13 <= s.scenario.head.radius <= 0.17
    assert seen == {1.5, 2.0}


@pytest.mark.parametrize("edit, key, what", [
    (("seed = 11", "seed = -1"), "family.seed", "must be an integer"),
    (("[params]\n", "[params]\n\"head.contact_radius\" = { uniform = [0.2, 0.1] }\n"), "params.head.contact_radius", "lo <= hi"),
    (("[params]\n", "[params]\n\"head.contact_radius\" = { gauss = [0.2, 0.1] }\n"), "params.head.contact_radius", "exactly one of"),
    (("[params]\n", "[params]\n\"robot.q0[2]\" = 0.1\n"), "params.robot.q0[2]", "generated by [generate.start]"),
    (("[params]\n", "[params]\n\"head.nose\" = 0.1\n"), "head.nose", "unknown key"),
    (("[params]\n", "[params]\n\"task.waypoints[3].t\" = 0.1\n"), "params.task.waypoints[3].t", "generated"),
    (("[params]\n", "[params]\n\"scene.boxes[0].size\" = 1\n"), "params.scene.boxes[0].size", "'scene' is not in the base"),
    (("duration = 1.5", "duration = -1.5"), "base.scenario.duration", "must be > 0"),
    (("radius = 0.15", "radius = 0.15\nsize = 3"), "base.head.size", "unknown key"),
    (("[base.controller]", "[base.controller]\nnullspace_stiffness = -1"), "controller.nullspace_stiffness", ""),
    (("lean_depth = ", "links = [\"panda_link9\"]\nlean_depth = "), "generate.head.links[0]", "unknown 'panda_link9'"),
    (("spread = 0.2", "spread = 0.2\nmargin = 3.0"), "generate.start.centres[0][0]", "not inside the limits"),
    (("box_min = [0.45, -0.1, 0.25]", "box_min = [2.45, -0.1, 0.25]"), "generate.task.box_max[0]", "must be >="),
    (("box_min = [0.45, -0.1, 0.25]\nbox_max = [0.55, 0.1, 0.35]", "box_min = [1.45, -0.1, 0.25]\nbox_max = [1.55, 0.1, 0.35]"),
     "generate.task", "no acceptable sample in 100 tries"),
    (("peak_speed = 0.5", "peak_speed = 0.0"), "generate.task.peak_speed", "must be > 0"),
    (("[generate.head]", "[expect.ns_qp]\nh_min_negative = \"<= x\"\n\n[generate.head]"), "expect.ns_qp.h_min_negative", "not a number"),
    (("[generate.head]", "[expect.ns_qp]\nspeeding = \"<= 0\"\n\n[generate.head]"), "expect.ns_qp.speeding", "unknown rate"),
])
def test_bad_family_files_name_file_and_key(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             edit: tuple[str, str], key: str, what: str) -> None:
    text = TINY.read_text()
    assert edit[0] in text
    bad = tmp_path / "tests" / "data" / "bad.toml"  # robot.urdf is ../../models/panda.urdf
    bad.parent.mkdir(parents=True)
    (tmp_path / "models").symlink_to(ROOT / "models")
    bad.write_text(text.replace(edit[0], edit[1], 1))
    out = tmp_path / "out.toml"
    assert main(["campaign", "sample", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"nscbf: error: {bad}") and f": {key}" in err and what in err, err
    assert not out.exists()


def test_sample_cli_prints_a_file_that_nscbf_run_accepts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["campaign", "sample", str(TINY), "--index", "4"]) == 0
    text = capsys.readouterr().out
    path = tmp_path / "ep.toml"
    path.write_text(text)
    assert scn.load(path).name == "tiny-000004"
    assert text.split("\n", 1)[1] == fam.sample(fam.load(TINY), 4).toml().split("\n", 1)[1]
    assert main(["campaign", "sample", str(TINY), "--index", "-1"]) == 2
    with pytest.raises(ScenarioError, match="no_such.toml: cannot read"):
        fam.load(tmp_path / "no_such.toml")


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios" / "families").glob("*.toml")), ids=lambda p: p.stem)
def test_every_shipped_family_samples_valid_scenarios(path: Path, tmp_path: Path) -> None:
    """Each shipped family loads and its first episodes are ordinary scenario files (the loader's checks),
    with the start posture inside the joint limits and the episode named after the family."""
    f = fam.load(path)
    model = nscbf.RobotModel.from_urdf(str(ROOT / "models" / "panda.urdf"))
    sampled = 0
    for i in range(3):
        try:
            ep = fam.sample(f, i)
        except ScenarioError as e:  # a generator that ran out of tries: named, and rare
            assert "max_tries" in str(e)
            continue
        (tmp_path / f"{i}.toml").write_text(ep.toml())
        sc = scn.load(tmp_path / f"{i}.toml")
        q0 = np.asarray(sc.robot.q0)
        assert np.all(q0 >= np.asarray(model.q_min)) and np.all(q0 <= np.asarray(model.q_max))
        assert sc.name.startswith(f.name)
        sampled += 1
    assert sampled >= 2
