"""The `nscbf` command: help texts, exit codes, messages that name the file and key, nothing written on
bad input, and a short run that writes both files with the promised keys."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from nscbf.cli import main

from conftest import REPO
from test_scenario import BASE, edit

REQUIRED_KEYS = {
    "scenario", "variant", "seed", "duration_s", "steps", "wall_s", "task_error_final_m", "q_mid_dist_max",
    "h_min", "h_min_t", "d_min_m", "d_min_t", "ttc_s", "qp_active_intervals", "qp_infeasible_ticks",
    "tank_min", "contacts",
}


def short(duration: float) -> str:
    """BASE shortened: its waypoints at 0.5 s and 1.0 s move to duration/2 and duration."""
    return edit("duration = 1.0", f"duration = {duration}").replace("t = 0.5", f"t = {duration / 2}").replace(
        "t = 1.0", f"t = {duration}")


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as e:  # argparse exits for --help and usage errors
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def test_help_explains_commands_and_exit_codes(capsys) -> None:
    code, out, _ = run_cli(["--help"], capsys)
    assert code == 0
    for words in ("run", "MCAP", "exit codes", "2 bad input"):
        assert words in out


def test_run_help_explains_files_and_variants(capsys) -> None:
    code, out, _ = run_cli(["run", "--help"], capsys)
    assert code == 0
    for words in ("DIR/<name>.mcap", "DIR/<name>.metrics.json", "--variant", "ns_qp", "no_qp", "no_ns", "all",
                  "<name>-<variant>", "exit codes", "--out", "recordings", "--quiet"):
        assert words in out, words


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["run"], "SCENARIO"),
        (["run", "x.toml", "--variant", "fast"], "invalid choice: 'fast'"),
        (["fly"], "invalid choice: 'fly'"),
        ([], "required"),
    ],
)
def test_bad_arguments_exit_2(capsys, argv: list[str], words: str) -> None:
    code, _, err = run_cli(argv, capsys)
    assert code == 2
    assert err.startswith("nscbf: error: ") and words in err.splitlines()[0], err
    assert "usage: nscbf" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("seed = 3", "seed = 3\nspeed = 1", "scenario.speed"),
        ("radius = 0.1", "radius = -0.1", "head.radius"),
        ("-2.2, 0.0, 2.0", "-0.01, 0.0, 2.0", "robot.q0[3]"),
        ("nullspace_stiffness = 10.0", "nullspace_stiffness = 0.0", "controller.nullspace_stiffness"),
    ],
)
def test_bad_scenario_exits_2_and_writes_nothing(tmp_path: Path, capsys, old: str, new: str, key: str) -> None:
    scenario = tmp_path / "bad.toml"
    scenario.write_text(edit(old, new))
    out_dir = tmp_path / "out"
    code, _, err = run_cli(["run", str(scenario), "--out", str(out_dir), "--variant", "all"], capsys)
    assert code == 2
    assert err.startswith(f"nscbf: error: {scenario}: {key}: "), err
    assert "Traceback" not in err
    assert not out_dir.exists()


def test_missing_scenario_file_exits_2(tmp_path: Path, capsys) -> None:
    code, _, err = run_cli(["run", str(tmp_path / "none.toml"), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and err.startswith(f"nscbf: error: {tmp_path / 'none.toml'}: cannot read"), err
    assert not (tmp_path / "o").exists()


def test_out_that_is_a_file_exits_2(tmp_path: Path, capsys) -> None:
    scenario = tmp_path / "ok.toml"
    scenario.write_text(BASE)
    target = tmp_path / "file"
    target.write_text("x")
    code, _, err = run_cli(["run", str(scenario), "--out", str(target)], capsys)
    assert code == 2 and "--out" in err and "not a folder" in err
    assert target.read_text() == "x"


def test_short_run_writes_recording_and_metrics(tmp_path: Path, capsys) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(short(0.3))
    out_dir = tmp_path / "rec"
    code, out, err = run_cli(["run", str(scenario), "--out", str(out_dir)], capsys)
    assert code == 0, err
    mcap, metrics_path = out_dir / "tiny.mcap", out_dir / "tiny.metrics.json"
    assert mcap.stat().st_size > 0
    metrics = json.loads(metrics_path.read_text())
    assert REQUIRED_KEYS <= set(metrics), REQUIRED_KEYS - set(metrics)
    assert metrics["scenario"] == "tiny" and metrics["variant"] == "ns_qp" and metrics["seed"] == 3
    assert metrics["steps"] == 300 and metrics["duration_s"] == pytest.approx(0.3)
    assert "error" not in metrics
    assert "h_min" in out and "tiny.mcap" in out  # the summary table and what was written
    assert sorted(p.name for p in out_dir.iterdir()) == ["tiny.mcap", "tiny.metrics.json"]  # no temp files


def test_variant_all_writes_three_pairs(tmp_path: Path, capsys) -> None:
    scenario = tmp_path / "short.toml"
    scenario.write_text(short(0.2))
    code, out, err = run_cli(["run", str(scenario), "--out", str(tmp_path), "--variant", "all", "--quiet"], capsys)
    assert code == 0, err
    assert out == ""
    for v in ("ns_qp", "no_qp", "no_ns"):
        m = json.loads((tmp_path / f"tiny-{v}.metrics.json").read_text())
        assert m["variant"] == v
        assert "main_task_deviation_m" in m and "main_task_deviation_rad" in m
        assert (tmp_path / f"tiny-{v}.mcap").stat().st_size > 0


def test_module_entry_point(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "nscbf", "run", str(tmp_path / "none.toml")],
                          capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 2
    assert proc.stderr.startswith("nscbf: error: ") and "Traceback" not in proc.stderr


def test_failing_episode_exits_1_and_logs_the_error(tmp_path: Path, capsys, monkeypatch) -> None:
    from mcap.reader import make_reader
    from foxglove_schemas_protobuf.Log_pb2 import Log

    from nscbf.errors import PlantError
    from nscbf.plant import Plant

    real_integrate = Plant.integrate

    def failing_integrate(self):  # the episode's mj_step2 (the native stepper wrote ctrl)
        if self.time >= 0.05:
            raise PlantError(f"t = {self.time:.3f} s: MuJoCo warning mjWARN_BADQACC in mj_step2 (injected)")
        real_integrate(self)

    monkeypatch.setattr(Plant, "integrate", failing_integrate)
    scenario = tmp_path / "fail.toml"
    scenario.write_text(BASE)
    code, _, err = run_cli(["run", str(scenario), "--out", str(tmp_path / "o"), "--quiet"], capsys)
    assert code == 1
    assert err.startswith("nscbf: error: episode ns_qp failed: t = 0.050 s: MuJoCo warning mjWARN_BADQACC"), err
    metrics = json.loads((tmp_path / "o" / "tiny.metrics.json").read_text())
    # ticks 0..50 were seen and recorded; integrating tick 50 is what failed
    assert "mjWARN_BADQACC" in metrics["error"] and metrics["steps"] == 51
    with open(tmp_path / "o" / "tiny.mcap", "rb") as f:
        logs = [Log.FromString(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/log"])]
    errors = [l.message for l in logs if l.level == Log.Level.ERROR]
    assert errors and "mjWARN_BADQACC" in errors[0], [l.message for l in logs]


REFLEX_SCENE = BASE.replace("q0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8]",
                            "q0 = [-1.4387, -1.0414, 1.3441, -2.1406, 1.0086, 1.6801, 0.3176]").replace(
    "nullspace_stiffness = 10.0",
    # a deliberately unsound null-space impedance (stiff, barely damped, no saturation) from a far start,
    # without the speed guard (which holds even this one)
    "nullspace_stiffness = 40.0\nnullspace_damping = 1.0\nnullspace_velocity_limit = 1e6\nspeed_guard = false")


@pytest.mark.parametrize("reflex", ["log", "stop"])
def test_joint_speed_reflex_is_logged_counted_and_can_stop(tmp_path: Path, capsys, reflex: str) -> None:
    text = REFLEX_SCENE.replace("[controller]", f'[plant]\nreflex = "{reflex}"\n\n[controller]')
    text = text.replace("duration = 1.0", "duration = 0.2").replace("t = 0.5", "t = 0.1").replace("t = 1.0", "t = 0.2")
    scenario = tmp_path / "reflex.toml"
    scenario.write_text(text)
    code, out, err = run_cli(["run", str(scenario), "--out", str(tmp_path), "--variant", "no_qp"], capsys)
    metrics = json.loads((tmp_path / "tiny.metrics.json").read_text())
    assert metrics["qd_limit_violation_ticks"] >= 1 and metrics["speed_reflex_events"] >= 1
    assert "warning: no_qp: joint speed above the Panda's limit" in out
    if reflex == "stop":
        assert code == 1 and "joint speed limit: panda_joint" in err and 'plant.reflex = "stop"' in err
        assert metrics["qd_limit_violation_ticks"] == 1  # it ended at the first violating tick
    else:
        assert code == 0, err
        assert metrics["steps"] == 200


def test_speed_guard_holds_even_the_unsound_null_space(tmp_path: Path, capsys) -> None:
    """The reflex scene with the speed guard on (the default): the rate limit spends its budget on the
    guard's correction first (docs/nominal-controller.md, Limits), so even this null-space impedance keeps
    every joint within 0.95 qd_max (before that ordering, the same scene passed qd_max with the guard on)."""
    text = REFLEX_SCENE.replace("\nspeed_guard = false", "")
    text = text.replace("duration = 1.0", "duration = 0.2").replace("t = 0.5", "t = 0.1").replace("t = 1.0", "t = 0.2")
    scenario = tmp_path / "guarded.toml"
    scenario.write_text(text)
    code, out, err = run_cli(["run", str(scenario), "--out", str(tmp_path), "--variant", "no_qp"], capsys)
    assert code == 0, err
    metrics = json.loads((tmp_path / "tiny.metrics.json").read_text())
    assert metrics["speed_guard_ticks"] > 0
    assert metrics["qd_limit_violation_ticks"] == 0 and metrics["qd_limit_ratio_max"] <= 0.95 * 1.01


def test_summary_shows_max_task_error_and_a_dash_beyond_the_ttc_horizon() -> None:
    from nscbf.cli import TTC_HORIZON_S, summary_table
    rows = [{"variant": "ns_qp", "task_error_max_m": 0.031, "task_error_final_m": 0.0, "ttc_s": 1_749_341.0},
            {"variant": "no_qp", "task_error_max_m": 0.001, "ttc_s": 0.37}, {"variant": "no_ns", "ttc_s": None}]
    lines = summary_table(rows).splitlines()
    assert "task err max mm" in lines[0]
    assert "31.000" in lines[2] and "1749341" not in lines[2] and "–" in lines[2]
    assert "0.37" in lines[3]
    assert TTC_HORIZON_S == 10.0


def test_episode_warnings_name_what_went_wrong() -> None:
    from nscbf.cli import episode_warnings
    m = {"duration_s": 6.0, "steps": 6000, "qd_limit_violation_ticks": 3, "qd_limit_ratio_max": 1.2,
         "speed_reflex_events": 1, "speed_guard_ticks": 40, "stiffness_restored_t": None, "k_n_final_ratio": 0.5, "fallback_ticks": 250,
         "main_task_flag": "fallback", "main_task_deviation_m": 0.012, "main_task_deviation_t": 2.5, "contacts": 0,
         "tip_angular_speed_violation_ticks": 7, "tip_angular_speed_max_rad_s": 2.9,
         "q_limit_violation_ticks": 12, "q_limit_margin_min_rad": -0.0123, "q_limit_margin_min_t": 1.25}
    w = "\n".join(episode_warnings(m))
    assert "3 ticks (up to 1.20 x qd_max; 1 reflex events)" in w
    assert "not restored by the end (k at 50 % of nominal)" in w
    assert "speed guard held a joint or the tip on 40 ticks (0.040 s)" in w
    assert "fallback acted for 0.250 s (250 ticks)" in w
    assert "12.0 mm from no_qp at t = 2.500 s (cause: fallback)" in w
    assert "tip turning faster than 2.5 rad/s on 7 ticks (up to 2.90 rad/s)" in w
    assert "beyond its position limit (in the mechanical stop) on 12 ticks (by up to 0.0123 rad at t = 1.250 s" in w
    assert episode_warnings({"duration_s": 1.0, "steps": 1000, "stiffness_restored_t": 0.0}) == []


def test_the_longest_scenario_validation_accepts_is_prepared_and_only_kept_series_are_capped(tmp_path: Path) -> None:
    """3600 s at 10 kHz (the validation's limits): the CLI's path (prepare, no series kept, flat memory)
    accepts it; keeping its series (the API's keep_series) is refused up front, naming the key, with
    nothing written."""
    from nscbf import runner, scenario as scn
    from nscbf.errors import ScenarioError

    path = tmp_path / "long.toml"
    path.write_text(short(3600.0).replace("[scenario]", "[scenario]\ncontrol_rate_hz = 10000", 1))
    prep = runner.prepare(path, "all", tmp_path / "out")
    assert prep.scenario.steps == 36_000_000
    with pytest.raises(ScenarioError, match="scenario.duration: .*keep_series"):
        runner.run_episode(scn.load(path), "ns_qp", tmp_path / "out", progress=False, keep_series=True)
    assert not (tmp_path / "out").exists()
