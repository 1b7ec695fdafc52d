"""The output lifecycle of `nscbf run`: the recording is written as <stem>.mcap.partial and renamed once
complete; SIGINT, SIGTERM and SIGHUP end the episode with complete files; a SIGKILL loses at most 100 ms
of simulated time, leaves no stale metrics file, and `nscbf recover` rebuilds a file that the strict
(indexed) reader and `nscbf report` accept. Every process here is a real subprocess."""

import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message

from nscbf.recording import Scan, read_recording, series_for_metrics
from test_readback import short_scenario

NSCBF = [sys.executable, "-m", "nscbf"]
DT = 1e-3


def _as_in_a_terminal() -> None:
    """SIGINT at its default disposition in the child, as for a command run in a terminal: a test run in a
    shell's background (CI scripts, nohup) inherits SIGINT ignored, and nscbf then keeps ignoring Ctrl-C
    as a background job should, which is not what these tests are about."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_run(scenario: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([*NSCBF, "run", str(scenario), "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_in_a_terminal)


def truth_ticks(partial: Path) -> int:
    """/truth messages in a snapshot of the growing .partial file, counted from its records without decoding
    them. Decoding is slow (read_recording takes 177 s over the 87 MB that this 600 s episode writes in 8 s
    of wall time, and the wait that decoded the growing file took 1-3 s here), so that wait could outlast the
    episode under load, and Popen.send_signal then sends nothing to a process that has exited 0: the
    likely cause of the failure of 2026-12-25 (exit 0, empty stderr), which had looked like a lost signal."""
    channels: set[int] = set()
    ticks = 0
    for record in Scan(partial).records(io.BytesIO(partial.read_bytes())):
        if isinstance(record, Channel) and record.topic == "/truth":
            channels.add(record.id)
        elif isinstance(record, Message) and record.channel_id in channels:
            ticks += 1
    return ticks


def wait_for_episode(out: Path, stem: str, proc: subprocess.Popen, ticks: int = 200) -> None:
    """Until the episode is well under way: its .partial file holds `ticks` ticks of /truth."""
    partial = out / f"{stem}.mcap.partial"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if partial.exists() and partial.stat().st_size > 0 and truth_ticks(partial) >= ticks:
            assert proc.poll() is None, "the episode ended while its .partial file was being read"
            return
        time.sleep(0.05)
    raise AssertionError("the episode did not start")


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_mid_episode_leaves_a_complete_recording_and_metrics(tmp_path, sig, code) -> None:
    # 600 s of simulated time run in about 8 s of wall time; the wait above takes a fraction of a second
    scenario = short_scenario(tmp_path, duration=600.0)
    out = tmp_path / "out"
    proc = start_run(scenario, out)
    wait_for_episode(out, "join_boxes", proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "Traceback" not in err and f"interrupted ({signal.Signals(sig).name})" in err
    assert sorted(p.name for p in out.iterdir()) == ["join_boxes.mcap", "join_boxes.metrics.json"]
    metrics = json.loads((out / "join_boxes.metrics.json").read_text())
    assert metrics["error"] == "interrupted" and 0 < metrics["steps"] < 600000
    with open(out / "join_boxes.mcap", "rb") as f:  # the strict reader: summary and footer present
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        final = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/metrics"])]
    assert stats.message_count > 0
    assert final == [{**metrics, "qp_active_intervals": [
        {"start": a, "end": b} for a, b in metrics["qp_active_intervals"]]}]


def test_ctrl_c_during_start_up_exits_130_without_a_traceback(tmp_path) -> None:
    """From imports to the first tick (what a user hitting Ctrl-C early meets): one line, exit 130, no
    half-written file."""
    scenario = short_scenario(tmp_path, duration=0.5)
    for delay in (0.2, 0.5, 0.9, 1.4):
        out = tmp_path / f"out{delay}"
        proc = start_run(scenario, out)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        left = sorted(p.name for p in out.iterdir()) if out.exists() else []
        if proc.returncode in (0, -signal.SIGINT) and left == ["join_boxes.mcap", "join_boxes.metrics.json"]:
            # the run was already over (-SIGINT: the signal came while the interpreter was shutting down,
            # after the files were complete): nothing to check at this delay
            assert "Traceback" not in err, (delay, err)
            continue
        assert proc.returncode == 130 and "Traceback" not in err, (delay, err)
        assert err.strip().splitlines()[-1] == "nscbf: interrupted (SIGINT)"
        assert left in ([], ["join_boxes.mcap", "join_boxes.metrics.json"]), (delay, left)


KILLED = textwrap.dedent("""
    import os, signal, sys
    from nscbf import runner, scenario
    KILL_AT = float(sys.argv[3])

    class Killer:
        # the per-tick step_trace hook: called after the native stepper's tick t (recorded into the open
        # chunk), before mj_step2; dies there as a SIGKILL from outside would
        def add(self, t, *tick):
            if t >= KILL_AT:
                os.kill(os.getpid(), signal.SIGKILL)  # no close, no destructors, no atexit

    runner.run_episode(scenario.load(sys.argv[1]), "ns_qp", sys.argv[2], progress=False, step_trace=Killer())
""")


def test_sigkill_loses_at_most_100_ms_no_stale_metrics_and_recover_rebuilds_the_file(tmp_path, capsys) -> None:
    from nscbf.cli import main

    scenario = short_scenario(tmp_path, duration=1.2)
    out = tmp_path / "out"
    # A complete earlier run: its metrics must not survive a killed re-run.
    assert main(["run", str(scenario), "--out", str(out), "--quiet"]) == 0
    kill_at = 0.95
    proc = subprocess.run([sys.executable, "-c", KILLED, str(scenario), str(out), str(kill_at)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert not (out / "join_boxes.metrics.json").exists(), "a stale metrics file beside the new recording"
    partial = out / "join_boxes.mcap.partial"
    rec = read_recording(partial)
    assert not rec.complete
    last_tick = float(series_for_metrics(rec)["t"][-1])
    lost = kill_at - (last_tick + DT)  # ticks before kill_at were all recorded when it died
    assert -1e-9 <= lost <= 0.1 + 1e-9, (kill_at, last_tick)

    capsys.readouterr()
    assert main(["recover", str(partial)]) == 0
    said = capsys.readouterr().out
    fixed = out / "join_boxes.mcap"
    assert f"into {fixed}" in said and "recovered" in said
    kept = int(said.split("recovered ")[1].split()[0])
    with open(fixed, "rb") as f:
        reader = make_reader(f)  # indexed: needs the summary
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    assert summary.statistics.message_count == kept > 0
    assert metadata == rec.metadata
    assert attachments["join_boxes_short.toml"] == scenario.read_bytes()
    assert attachments["panda.urdf"].startswith(b"<?xml")
    again = read_recording(fixed)
    assert again.complete and len(again["/truth"]) == len(rec["/truth"])
    assert main(["report", str(out), "--out", str(tmp_path / "figs")]) == 0
    assert (tmp_path / "figs" / "table1.md").exists()
    os.remove(fixed)
