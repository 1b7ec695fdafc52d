"""`nscbf check`: passes on a consistent scenario + baseline, fails (exit 1, the right row marked FAIL)
when a baseline or an expectation is deliberately broken in a temporary copy, and exits 2 on bad input
before running anything."""

import json
from pathlib import Path

import pytest

from nscbf import check
from nscbf.cli import main

from test_scenario import BASE

EXPECT = """
[expect]
h_min = ">= 0"
contacts = "== 0"

[expect.no_ns]
qp_infeasible_ticks = "== 0"
"""


def write_scenario(folder: Path, text: str = BASE + EXPECT) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "tiny.toml"
    path.write_text(text, encoding="utf-8")
    return path


def run_check(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(["check", "--quiet", "--jobs", "1", *argv])
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def rows_of(table: str) -> list[list[str]]:
    """The table's body rows split on runs of two or more spaces (cells hold single spaces)."""
    import re

    lines = table.splitlines()
    return [re.split(r"\s{2,}", line.strip()) for line in lines[2:] if line.strip() and not line.startswith(" ")
            and "passed," not in line]


@pytest.fixture(scope="module")
def baselined(tmp_path_factory) -> tuple[Path, Path]:
    """A scenario with a baseline written by --update-baselines (runs the three variants once)."""
    root = tmp_path_factory.mktemp("check")
    path = write_scenario(root / "scenarios")
    code = main(["check", "--quiet", "--jobs", "1", "--update-baselines", "--out", str(root / "out"), str(path)])
    assert code == 0
    return path, root


def test_update_then_check_passes(baselined, capsys) -> None:
    path, root = baselined
    base = json.loads((path.parent / "baselines" / "tiny.json").read_text())
    assert base["format"] == check.BASELINE_FORMAT
    assert set(base["variants"]) == {"ns_qp", "no_qp", "no_ns"}
    assert "h_min" in base["variants"]["ns_qp"] and "main_task_deviation_m" in base["variants"]["ns_qp"]
    code, out, _ = run_check(["--out", str(root / "out2"), str(path)], capsys)
    assert code == 0, out
    assert "FAIL" not in out
    assert out.strip().endswith("0 failed")


def test_broken_baseline_fails_on_its_row(baselined, tmp_path, capsys) -> None:
    path, _ = baselined
    copy = write_scenario(tmp_path / "scenarios", path.read_text())
    doc = json.loads((path.parent / "baselines" / "tiny.json").read_text())
    doc["variants"]["no_qp"]["d_min_m"]["value"] += 0.05  # far outside its 2 mm tolerance
    (copy.parent / "baselines").mkdir()
    (copy.parent / "baselines" / "tiny.json").write_text(json.dumps(doc))
    code, out, _ = run_check(["--out", str(tmp_path / "out"), str(copy)], capsys)
    assert code == 1
    failed = [r for r in rows_of(out) if r[-1] == "FAIL"]
    assert [(r[1], r[2]) for r in failed] == [("no_qp", "d_min_m")]
    assert abs(float(failed[0][5]) + 0.05) < 1e-9  # delta = got - (base + 0.05)


def test_broken_expectation_fails_on_its_row(baselined, tmp_path, capsys) -> None:
    path, _ = baselined
    copy = write_scenario(tmp_path / "scenarios", path.read_text().replace('h_min = ">= 0"', 'h_min = ">= 100"'))
    (copy.parent / "baselines").mkdir()
    (copy.parent / "baselines" / "tiny.json").write_text((path.parent / "baselines" / "tiny.json").read_text())
    code, out, _ = run_check(["--out", str(tmp_path / "out"), str(copy)], capsys)
    assert code == 1
    failed = [r for r in rows_of(out) if r[-1] == "FAIL"]
    assert [(r[1], r[2], r[3]) for r in failed] == [("ns_qp", "h_min", ">= 100")]


def test_missing_baseline_is_a_failure(tmp_path, capsys) -> None:
    path = write_scenario(tmp_path / "scenarios")
    code, out, _ = run_check(["--out", str(tmp_path / "out"), str(path)], capsys)
    assert code == 1
    assert any(r[2] == "baseline" and r[-1] == "FAIL" for r in rows_of(out))


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (BASE + '[expect]\nh_min = "about 0"\n', "expect.h_min: 'about 0' is not a condition"),
        (BASE + '[expect]\nh_min = ">= x"\n', "expect.h_min: 'x' is not a number"),
        (BASE + '[expect.fast]\nh_min = ">= 0"\n', "expect.fast: unknown variant"),
        (BASE + '[expect.no_qp]\nh_min = 0\n', "expect.no_qp.h_min: "),
    ],
)
def test_bad_expectations_exit_2_before_running(tmp_path, capsys, text: str, words: str) -> None:
    path = write_scenario(tmp_path / "scenarios", text)
    out_dir = tmp_path / "out"
    code, _, err = run_check(["--out", str(out_dir), str(path)], capsys)
    assert code == 2
    assert words in err and str(path) in err
    assert not out_dir.exists()  # nothing ran, nothing written


def test_bad_baseline_file_exits_2(tmp_path, capsys) -> None:
    path = write_scenario(tmp_path / "scenarios")
    (path.parent / "baselines").mkdir()
    (path.parent / "baselines" / "tiny.json").write_text('{"format": 1, "variants": {"ns_qp": {"h_min": {"value": "x"}}}}')
    code, _, err = run_check(["--out", str(tmp_path / "out"), str(path)], capsys)
    assert code == 2
    assert "variants.ns_qp.h_min.value" in err


def test_unknown_scenario_file_exits_2(tmp_path, capsys) -> None:
    code, _, err = run_check([str(tmp_path / "nope.toml")], capsys)
    assert code == 2
    assert "nope.toml" in err
