"""The bad-input corpus: every case is something a user can hand nscbf, and each must give a clear error
naming the culprit (file, key, link, joint or argument), the promised exit code, no traceback, and
nothing written. Scenario and URDF cases are data (tests/bad_inputs/*.toml: a text edit of the base
scenario or of models/panda.urdf, and the words the message must contain); output-folder, disk, CLI and
API cases are below. The CLI runs in-process (cli.main) except for a few real subprocesses that prove
there is no traceback on stderr.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from nscbf.cli import EXIT_BAD_INPUT, EXIT_FAILED, main

from conftest import REPO

CORPUS = REPO / "tests" / "bad_inputs"
BASE = CORPUS / "base.toml"
URDF = REPO / "models" / "panda.urdf"


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as e:  # argparse exits on usage errors
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_clean_error(code: int, err: str, expected_code: int, words: list[str]) -> None:
    assert code == expected_code, err
    assert err.startswith("nscbf: error: "), err
    assert "Traceback" not in err, err
    for w in words:
        assert w in err, (w, err)


def files_below(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*")) if folder.exists() else []


def scenario_text(urdf: Path = URDF) -> str:
    """The base scenario with its URDF path made absolute (the case files live in tmp_path)."""
    return BASE.read_text().replace('urdf = "../../models/panda.urdf"', f'urdf = "{urdf}"')


def edited(text: str, replace: list[list[str]], append: str = "") -> str:
    for old, new in replace:
        assert old in text, f"corpus edit target missing: {old!r}"
        text = text.replace(old, new, 1)
    return text + append


def load_cases(name: str) -> list:
    cases = tomllib.loads((CORPUS / name).read_text())["case"]
    return [pytest.param(c, id=c["id"]) for c in cases]


# ---- output folder and disk -------------------------------------------------------------------

def test_out_below_a_regular_file(tmp_path, capsys) -> None:
    (tmp_path / "plain").write_text("x")
    code, _, err = run_cli(["run", str(BASE), "--out", str(tmp_path / "plain" / "out")], capsys)
    assert_clean_error(code, err, EXIT_BAD_INPUT, ["--out", "plain", "not a folder"])
    assert files_below(tmp_path) == [tmp_path / "plain"]


def test_out_is_a_regular_file(tmp_path, capsys) -> None:
    (tmp_path / "plain").write_text("x")
    code, _, err = run_cli(["run", str(BASE), "--out", str(tmp_path / "plain")], capsys)
    assert_clean_error(code, err, EXIT_BAD_INPUT, ["--out", "plain", "not a folder"])
    assert (tmp_path / "plain").read_text() == "x"


@pytest.mark.parametrize("suffix", [".mcap", ".metrics.json"])
@pytest.mark.parametrize("variant", ["ns_qp", "all"])
def test_a_folder_where_an_output_file_goes(tmp_path, capsys, suffix, variant) -> None:
    stem = "base" if variant == "ns_qp" else "base-no_ns"
    (tmp_path / f"{stem}{suffix}").mkdir()
    code, _, err = run_cli(["run", str(BASE), "--out", str(tmp_path), "--variant", variant], capsys)
    assert_clean_error(code, err, EXIT_BAD_INPUT, ["--out", f"{stem}{suffix}", "is a folder"])
    assert files_below(tmp_path) == [tmp_path / f"{stem}{suffix}"]


def test_read_only_output_folder(tmp_path, capsys, monkeypatch) -> None:
    """A read-only file system: a real read-only tmpfs where this process may mount one (root), otherwise
    the write probe is made to fail as the kernel would (EROFS)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    mounted = os.geteuid() == 0 and subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=64k,ro", "tmpfs", str(ro)], capture_output=True).returncode == 0
    if not mounted:
        import errno
        import tempfile

        def read_only(*args, **kwargs):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))

        monkeypatch.setattr(tempfile, "TemporaryFile", read_only)
    try:
        code, _, err = run_cli(["run", str(BASE), "--out", str(ro / "out")], capsys)
        assert_clean_error(code, err, EXIT_BAD_INPUT, ["--out", str(ro), "Read-only file system"])
        assert files_below(ro) == []
    finally:
        if mounted:
            subprocess.run(["umount", str(ro)], check=True)


LIMITED = """\
import resource, sys
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))  # Python ignores SIGXFSZ: writes get EFBIG
from nscbf.cli import main
sys.exit(main(sys.argv[2:]))
"""


def test_disk_full_during_the_episode(tmp_path) -> None:
    """The recording hits a file-size limit (EFBIG, as a full disk gives ENOSPC) in mid-episode: exit 1, one
    clean message, the metrics file marked with the error; no traceback."""
    scenario = tmp_path / "long.toml"
    scenario.write_text(edited(scenario_text(), [["duration = 0.05", "duration = 1.0"], ["t = 0.05", "t = 1.0"]]))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-c", LIMITED, "60000", "run", str(scenario), "--out", str(out),
                           "--quiet"], capture_output=True, text=True, timeout=120)
    assert_clean_error(proc.returncode, proc.stderr, EXIT_FAILED, ["recording failed", "base.mcap",
                                                                  "File too large"])
    import json

    metrics = json.loads((out / "base.metrics.json").read_text())
    assert "File too large" in metrics["error"]
    assert 0 < metrics["steps"] < 1000  # the episode stopped when the recording could not grow
    assert (out / "base.mcap").stat().st_size <= 60000
