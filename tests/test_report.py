"""`nscbf report`: it writes non-empty PNGs and table1.md, and what the figures plot is the recording's data
(each line's x/y against the channels decoded here independently with `mcap.reader.make_reader` and
`json`, the shaded intervals against the metrics file), not pixels."""

import argparse
import json
import tomllib
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from test_readback import cut_in_the_middle, short_scenario

import nscbf
from nscbf import _native, runner
from nscbf.metrics import json_ready
from nscbf.report import (PAPER, add_report_parser, distances_figure, fig3_figure, fig4_figure,
                          load_episode, report)

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> dict[str, runner.EpisodeResult]:
    folder = tmp_path_factory.mktemp("report")
    results = runner.run(short_scenario(folder), variant="all", out_dir=folder / "rec", progress=False)
    assert all(r.error is None for r in results), [r.error for r in results]
    return {r.variant: r for r in results}


def raw(path: Path, topic: str, key: str) -> np.ndarray:
    """One field of a protobuf channel, straight from the file with mcap_protobuf (an oracle independent of
    nscbf.recording); "links.centre" is the field of each entry of a repeated field; "t" the tick time
    k * dt (the runner's time grid, dt = 1 ms here) from the log time."""
    with open(path, "rb") as f:
        items = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=[topic]))
    if key == "t":
        return np.rint(np.array([m.log_time for _, _, m, _ in items]) / 1e6) * 1e-3
    outer, _, inner = key.partition(".")
    if inner:
        return np.array([[getattr(e, inner) for e in getattr(d, outer)] for *_, d in items], dtype=float)
    return np.array([getattr(d, key) for *_, d in items], dtype=float)


def lines(fig) -> dict[str, object]:
    out = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            if line.get_gid():
                assert line.get_gid() not in out, f"two lines tagged {line.get_gid()}"
                out[line.get_gid()] = line
    return out


def spans(fig, kind: str) -> list[list[list[float]]]:
    """Per axes, the [start, end] of the shaded intervals of `kind`."""
    per_axes = []
    for ax in fig.axes:
        found = sorted((p.get_gid(), p) for p in ax.patches if (p.get_gid() or "").startswith(kind + "["))
        per_axes.append([[p.get_x(), p.get_x() + p.get_width()] for _, p in found])
    return per_axes


def test_report_writes_non_empty_pngs_and_the_table(recordings, tmp_path) -> None:
    folder = recordings["ns_qp"].mcap_path.parent
    written = report(folder, tmp_path / "out")
    names = sorted(p.name for p in written)
    assert names == sorted(["join_boxes-ns_qp-fig3.png", "join_boxes-fig4.png", "table1.md",
                            *[f"join_boxes-{v}-distances.png" for v in ("ns_qp", "no_qp", "no_ns")]])
    for p in written:
        if p.suffix == ".png":
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            img = matplotlib.image.imread(p)
            assert img.shape[0] > 300 and img.shape[1] > 600
            assert np.ptp(img[..., :3]) > 0.5, f"{p.name} is blank"  # something dark on white
    table = (tmp_path / "out" / "table1.md").read_text()
    assert f"| {PAPER['t']:.2f} |" in table and f"{PAPER['active'][0]:.2f}–{PAPER['active'][1]:.2f} s" in table
    for v, res in recordings.items():
        m = json.loads(res.metrics_path.read_text())
        row = next(line for line in table.splitlines() if line.startswith(f"| join_boxes-{v} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert float(cells[2]) == pytest.approx(m["h_min_t"], abs=5e-4)
        assert float(cells[3]) == pytest.approx(m["h_min"], abs=5e-4)
        assert float(cells[4]) == pytest.approx(m["d_at_h_min_m"], abs=5e-4)
        assert float(cells[5].split(" at ")[0]) == pytest.approx(m["d_min_m"], abs=5e-4)
        assert cells[6] == ("-" if m["ttc_s"] is None else f"{m['ttc_s']:.2f}")
        assert int(cells[8]) == m["qp_infeasible_ticks"] and int(cells[9]) == m["contacts"]


def test_fig3_plots_the_recorded_series(recordings) -> None:
    path = recordings["ns_qp"].mcap_path
    fig = fig3_figure(load_episode(path))
    got = lines(fig)
    t = raw(path, "/truth", "t")
    expected = {
        "truth_h_min": raw(path, "/truth", "h_min"),
        "ctrl_h_min": raw(path, "/safety", "h_min"),
        "k_applied": raw(path, "/safety", "k_applied"),
        "d_applied": raw(path, "/safety", "d_applied"),
        "k_n": raw(path, "/controller", "k_n"),
        "d_n": raw(path, "/controller", "d_n"),
    }
    assert set(got) == set(expected)
    for gid, y in expected.items():
        assert np.array_equal(got[gid].get_xdata(), t), gid
        assert np.array_equal(got[gid].get_ydata(), y, equal_nan=True), gid
    # the applied stiffness really varies in this episode, so the comparison is not of constants
    assert np.ptp(expected["k_applied"]) > 0.1
    m = json.loads(recordings["ns_qp"].metrics_path.read_text())
    assert m["qp_active_intervals"], "the short scenario should make the QP act"
    assert spans(fig, "active") == [m["qp_active_intervals"]] * 3
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels == ["h_min (m/s)", "k_n + Δk_n (Nm/rad)", "d_n + Δd_n (Nms/rad)"]
    assert fig.axes[-1].get_xlabel() == "t (s)" and "ns_qp" in fig.get_suptitle()


def test_fig4_plots_q_minus_q_mid_of_each_variant(recordings) -> None:
    model = nscbf.RobotModel.from_urdf(str(REPO / "models" / "panda.urdf"), tip="panda_hand_tcp")
    episodes = [load_episode(r.mcap_path) for r in recordings.values()]
    got = lines(fig4_figure("join_boxes", episodes))
    assert set(got) == {f"q_mid_dist:join_boxes-{v}" for v in recordings}
    for v, res in recordings.items():
        with open(res.mcap_path, "rb") as f:
            q = np.array([[j.position for j in d.joints] for *_, d in
                          make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                              topics=["/joint_states"])])
        line = got[f"q_mid_dist:join_boxes-{v}"]
        y = np.linalg.norm(q - np.asarray(model.q_mid), axis=1)
        assert np.array_equal(line.get_xdata(), raw(res.mcap_path, "/truth", "t"))
        assert np.allclose(line.get_ydata(), y, rtol=0, atol=1e-12)
        # the controller's own |q - q_mid| agrees (the sensor is exact; it is recorded at plotting precision,
        # PLOT_MANTISSA_BITS mantissa bits: relative error <= 2^-(bits + 1))
        assert np.allclose(line.get_ydata(), raw(res.mcap_path, "/controller", "q_mid_dist"),
                           rtol=2.0 ** -(_native.PLOT_MANTISSA_BITS + 1),
                           atol=1e-9)
        assert line.get_label().endswith(f"({v})")


def test_distances_figure_plots_truth_per_link_and_the_safety_distance(recordings) -> None:
    path = recordings["no_qp"].mcap_path
    model = nscbf.RobotModel.from_urdf(str(REPO / "models" / "panda.urdf"), tip="panda_hand_tcp")
    radii = np.array([c["radius"] for c in model.capsules()])
    head_radius = tomllib.loads(Path(recordings["no_qp"].metrics["scenario_file"]).read_text())["head"]["radius"]
    centre = raw(path, "/truth", "links.centre")
    fig = distances_figure(load_episode(path))
    got = lines(fig)
    t = raw(path, "/truth", "t")
    assert centre.shape[1] == len(radii) == 8
    for i in range(centre.shape[1]):
        assert np.array_equal(got[f"centre[{i}]"].get_xdata(), t)
        assert np.array_equal(got[f"centre[{i}]"].get_ydata(), centre[:, i])
        ds = got[f"safety_distance[{i}]"].get_ydata()
        assert np.allclose(ds, radii[i] + head_radius, rtol=0, atol=1e-15)
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert [s.split("\n")[0] for s in titles] == [c["link"] for c in model.capsules()]


def run_cmd(argv: list[str], capsys) -> tuple[int, str, str]:
    parser = argparse.ArgumentParser(prog="nscbf")
    add_report_parser(parser.add_subparsers())
    args = parser.parse_args(["report", *argv])
    code = args.func(args)
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_bad_input_exits_2_with_a_message(tmp_path, capsys) -> None:
    code, _, err = run_cmd([str(tmp_path / "missing")], capsys)
    assert code == 2 and err == f"nscbf: error: {tmp_path / 'missing'}: no such folder\n"
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, err = run_cmd([str(empty)], capsys)
    assert code == 2 and "no recordings (*.mcap)" in err
    (empty / "broken.mcap").write_bytes(b"garbage" * 100)
    code, _, err = run_cmd([str(empty), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "broken.mcap: not an MCAP file" in err
    assert not (tmp_path / "o").exists(), "nothing is written on bad input"


def test_cli_writes_and_lists_the_files(recordings, tmp_path, capsys) -> None:
    code, out, err = run_cmd([str(recordings["ns_qp"].mcap_path.parent), "--out", str(tmp_path / "o")], capsys)
    assert code == 0, err
    listed = [Path(line.removeprefix("wrote ")) for line in out.splitlines()]
    assert len(listed) == 6 and all(p.is_file() and p.stat().st_size > 0 for p in listed)


def test_a_cut_recording_is_drawn_up_to_its_last_complete_tick(recordings, tmp_path, capsys) -> None:
    folder = tmp_path / "cut"
    folder.mkdir()
    (folder / "join_boxes-ns_qp.mcap").write_bytes(cut_in_the_middle(recordings["ns_qp"].mcap_path))
    code, out, err = run_cmd([str(folder)], capsys)
    assert code == 0, err
    assert "nscbf: warning:" in err and "join_boxes-ns_qp.mcap" in err
    ep = load_episode(folder / "join_boxes-ns_qp.mcap")
    full_t = raw(recordings["ns_qp"].mcap_path, "/truth", "t")
    t = lines(fig3_figure(ep))["truth_h_min"].get_xdata()
    assert 0 < t.size < full_t.size and np.array_equal(t, full_t[: t.size])
    assert "join_boxes-ns_qp (incomplete)" in (folder / "report" / "table1.md").read_text()


def test_a_long_recording_is_drawn_from_a_bounded_number_of_points(recordings) -> None:
    """A recording of more ticks than bins (any over 2,048 ticks with the default MAX_BINS; here 64 bins
    for 1,500 ticks) is drawn from per-bin points: at most 4 per bin and line, each a recorded (t, value),
    with each bin's recorded min and max among them. What a line holds depends on the bins, not on the
    recording's length; the metrics still equal the metrics file, bit for bit."""
    path = recordings["ns_qp"].mcap_path
    ep = load_episode(path, max_bins=64)
    t = raw(path, "/truth", "t")
    m = ep.plot.ticks_per_bin
    assert m == 32 and len(ep.plot) == -(-t.size // m) <= 64
    got = lines(fig3_figure(ep))
    for gid, topic in (("truth_h_min", "/truth"), ("ctrl_h_min", "/safety"), ("k_applied", "/safety")):
        y = raw(path, topic, gid.removeprefix("truth_").removeprefix("ctrl_"))
        x_line, y_line = got[gid].get_xdata(), got[gid].get_ydata()
        assert x_line.size <= 4 * 64
        at = np.searchsorted(t, x_line)
        assert np.array_equal(t[at], x_line) and np.array_equal(y[at], y_line), gid
        for start in range(0, t.size, m):
            in_bin = (at >= start) & (at < start + m)
            assert y[start:start + m].min() in y_line[in_bin] and y[start:start + m].max() in y_line[in_bin], gid
    written = json.loads(recordings["ns_qp"].metrics_path.read_text())
    assert json.loads(json.dumps(json_ready(ep.metrics))) == {k: written[k] for k in ep.metrics}


def test_a_decimated_figure_looks_like_the_tick_by_tick_one(tmp_path) -> None:
    """Fig. 3 of 60,000 synthetic ticks (smooth swings, an oscillation of ~2 pixel columns' period, steps,
    spikes of one tick and a gap) drawn from the default 2,048 bins and tick by tick: the PNGs differ in
    almost no pixel (antialiasing), although the first holds over 10 times fewer points."""
    from nscbf.decimate import MAX_BINS, Decimator
    from nscbf.recording import RecordingInfo
    from nscbf.report import DRAWN, Episode

    n, dt = 60_000, 1e-3
    t = np.arange(n) * dt
    rng = np.random.default_rng(3)
    h = 0.5 + 0.3 * np.sin(t / 3.0) + 0.02 * np.sin(t * 40.0) + 0.1 * (t > 31.0)
    h[rng.integers(0, n, 30)] += 0.2  # spikes of one tick
    h[40_000:40_400] = np.nan  # a gap of 0.4 s
    k = np.where((t > 5) & (t < 9), 10.0 - 8.0 * np.sin((t - 5) * np.pi / 4), 10.0)
    # the dashed line smooth: the dash pattern follows the path's length, which a zigzag within a pixel
    # column changes (each dash is still there, shifted)
    ctrl = 0.45 + 0.3 * np.sin(t / 3.0)
    series = {"truth_h_min": h, "ctrl_h_min": ctrl, "k_applied": k, "d_applied": 3.5 + 0.1 * (k - 10.0),
              "k_n": np.full(n, 10.0), "d_n": np.full(n, 3.5)}
    assert set(series) == set(DRAWN)
    pngs = []
    for max_bins in (MAX_BINS, 65_536):
        plot = Decimator(max_bins)
        for s in range(0, n, 4096):
            plot.add(t[s:s + 4096], {name: y[s:s + 4096] for name, y in series.items()})
        ep = Episode(RecordingInfo(tmp_path / "synthetic-ns_qp.mcap", complete=True), n, 0.0, n * dt,
                     {"qp_active_intervals": [[5.0, 9.0]]}, {"dt": dt}, plot, [[6.0, 6.5]])
        fig = fig3_figure(ep)
        points = sum(line.get_xdata().size for line in lines(fig).values())
        fig.savefig(tmp_path / f"{max_bins}.png")
        pngs.append((points, matplotlib.image.imread(tmp_path / f"{max_bins}.png")[..., :3]))
    (few, decimated), (every, full) = pngs
    assert every == 6 * n and few < every / 10, (few, every)
    differ = np.abs(decimated - full).max(axis=2) > 0.25
    assert differ.mean() < 1e-3, f"{differ.sum()} pixels differ"
