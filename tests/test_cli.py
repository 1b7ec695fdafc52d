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

    real_step = Plant.step

    def failing_step(self, tau):
        if self.time >= 0.05:
            raise PlantError(f"t = {self.time:.3f} s: MuJoCo warning mjWARN_BADQACC in mj_step2 (injected)")
        real_step(self, tau)

    monkeypatch.setattr(Plant, "step", failing_step)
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
