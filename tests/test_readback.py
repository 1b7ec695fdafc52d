"""Reading a recording back: the metrics recomputed from the MCAP alone equal those the runner wrote (and
the per-tick series equal the runner's in-memory ones), and a file cut in the middle (a killed run)
still yields its earlier ticks."""

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from nscbf import runner
from nscbf.metrics import EpisodeMetrics, compute_metrics, json_ready, main_task_deviation
from nscbf.recording import (METRICS_SERIES, RecordingError, SeriesStream, aligned_series, metrics_params,
                             read_recording, series_for_metrics)

REPO = Path(__file__).resolve().parent.parent
#: Long enough for the head to reach the elbow (t = 1.0 s in join_boxes) and the QP to act.
DURATION = 1.5
#: Metrics-file keys that the recording cannot reproduce (identity, wall clock) or that need two runs.
#: What nscbf.metrics.deviation_metrics adds against the no_qp run.
DEVIATION_KEYS = {"main_task_deviation_m", "main_task_deviation_rad", "main_task_deviation_t",
                  "manipulability_at_deviation_max", "main_task_flag"}
NOT_FROM_ONE_RECORDING = {"scenario", "variant", "seed", "scenario_file", "wall_s", "steps_per_wall_s", "links",
                          "error",
                          # per (part, link) contacts and speeds, and the estimate at every tick: the
                          # recording keeps one part per link (/truth) and the estimate at 100 Hz (/people)
                          "parts", "contact_list", "contact_speed_max_m_s", "contact_speed_ratio_max",
                          "contacts_forbidden", "estimate_error_max_m", "estimate_age_max_s"} | DEVIATION_KEYS


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def to_toml(doc: dict[str, Any], prefix: str = "") -> str:
    """Enough TOML for a scenario: tables of scalars, arrays and inline tables, nested tables."""
    scalars = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    text = (f"[{prefix}]\n" if prefix else "") + "".join(s + "\n" for s in scalars)
    for k, v in doc.items():
        if isinstance(v, dict):
            text += "\n" + to_toml(v, f"{prefix}.{k}" if prefix else k)
    return text


def short_scenario(folder: Path, duration: float = DURATION) -> Path:
    """scenarios/join_boxes.toml cut to its first `duration` seconds (waypoints after it dropped)."""
    doc = tomllib.loads((REPO / "scenarios" / "join_boxes.toml").read_text())
    doc["scenario"]["duration"] = duration
    doc["robot"]["urdf"] = str(REPO / "models" / "panda.urdf")
    for table in ("task", "head"):
        doc[table]["waypoints"] = [w for w in doc[table]["waypoints"] if w["t"] <= duration]
    path = folder / "join_boxes_short.toml"
    path.write_text(to_toml(doc))
    return path


def cut_in_the_middle(path: Path) -> bytes:
    """The file's bytes up to the middle of its middle chunk: a killed run halfway through the ticks (a cut
    at half the bytes could fall into the meshes written at the start)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    middle = chunks[len(chunks) // 2]
    return path.read_bytes()[: middle.chunk_start_offset + middle.chunk_length // 2]


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> dict[str, runner.EpisodeResult]:
    folder = tmp_path_factory.mktemp("readback")
    results = runner.run(short_scenario(folder), variant="all", out_dir=folder, progress=False)
    assert all(r.error is None for r in results), [r.error for r in results]
    return {r.variant: r for r in results}


@pytest.fixture(scope="module")
def episode(episodes) -> runner.EpisodeResult:
    return episodes["ns_qp"]


def test_series_read_back_equal_the_runners(episode) -> None:
    rec = read_recording(episode.mcap_path)
    assert rec.complete and rec.problem is None
    series = series_for_metrics(rec)
    assert set(series) == set(METRICS_SERIES) | {"safety_distance_t"}
    for name in METRICS_SERIES:
        a, b = series[name], episode.series[name]
        if b.ndim == 3:  # per (part, link): the recording has one value per link, here of the one part
            assert b.shape[1] == 1, name
            b = b[:, 0]
        assert a.shape == b.shape, name
        # JSON numbers are written shortest-round-trip (ryu / repr), so the values are bit-identical.
        assert np.array_equal(a, b), (name, np.max(np.abs(a.astype(float) - b.astype(float))))


@pytest.mark.parametrize("variant", ["ns_qp", "no_qp", "no_ns"])
def test_metrics_recomputed_from_the_mcap_equal_the_metrics_file(episodes, variant) -> None:
    episode = episodes[variant]
    written = json.loads(episode.metrics_path.read_text())
    rec = read_recording(episode.mcap_path)
    assert rec.variant == variant
    again = compute_metrics(series_for_metrics(rec), **metrics_params(rec))
    # every key of the metrics file is either recomputed or known not to come from one recording
    assert set(written) - set(again) <= NOT_FROM_ONE_RECORDING, set(written) - set(again)
    assert set(again) <= set(written)
    if variant == "ns_qp":
        assert written["qp_active_ticks"] > 0, "the short scenario should make the QP act"
    worst = 0.0
    for key, value in again.items():
        w = written[key]
        if key == "qp_active_intervals":
            assert value == w, key  # same tick times, exactly
        elif isinstance(value, dict):  # per part: the one part's name and values
            assert value.keys() == w.keys() and all(abs(value[k] - w[k]) <= 1e-9 for k in value), key
        elif isinstance(value, (str, bool)) or isinstance(w, bool):
            assert value == w, key
        elif isinstance(value, int):
            assert value == w, key
        elif value is None or w is None:
            assert value is None and w is None, (key, value, w)
        else:
            assert math.isfinite(value), key
            worst = max(worst, abs(value - w))
            assert abs(value - w) <= 1e-9, (key, value, w)
    print(f"{variant}: largest metric difference MCAP vs metrics file: {worst:.3g}")


def test_main_task_deviation_from_the_mcaps_equals_the_metrics_file(episodes) -> None:
    base = series_for_metrics(read_recording(episodes["no_qp"].mcap_path))
    for v in ("ns_qp", "no_ns"):
        written = json.loads(episodes[v].metrics_path.read_text())
        dev_m, dev_rad = main_task_deviation(series_for_metrics(read_recording(episodes[v].mcap_path)), base)
        assert dev_m == written["main_task_deviation_m"] and dev_rad == written["main_task_deviation_rad"], v


def test_a_cut_file_yields_its_earlier_ticks(episode, tmp_path) -> None:
    full = read_recording(episode.mcap_path)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(cut_in_the_middle(episode.mcap_path))
    part = read_recording(cut)
    assert not part.complete and part.problem
    a, b = series_for_metrics(part), series_for_metrics(full)
    n, total = a["t"].size, b["t"].size
    # the recorder closes a chunk every 100 ms of simulated time, so at most the chunk open at the cut is lost
    assert total // 4 <= n < total, (n, total)
    for name in METRICS_SERIES:
        assert np.array_equal(a[name], b[name][:n]), name
    assert part.log == full.log[: len(part.log)] and part.log[0].message.startswith("episode start")
    assert part.metadata == full.metadata
    # metrics of the part are computable and bounded by the whole's
    m = compute_metrics(a, **metrics_params(part))
    assert m["steps"] == n and m["h_min"] >= compute_metrics(b, **metrics_params(full))["h_min"]


#: Series of the figures besides the metrics' (nscbf.report reads them optionally).
OPTIONAL = ["safety_distance_t", "truth_h_min", "k_applied", "d_applied", "k_n", "d_n"]


@pytest.mark.parametrize("chunk_ticks", [4096, 100, 7])
def test_the_stream_gives_the_whole_reads_series_chunk_by_chunk(episode, tmp_path, chunk_ticks) -> None:
    """SeriesStream is aligned_series(read_recording(...)) in pieces: every value and dtype, for a complete
    file and for one cut in the middle; it never holds much more than a chunk of messages."""
    cut = tmp_path / "cut.mcap.partial"
    cut.write_bytes(cut_in_the_middle(episode.mcap_path))
    for path in (episode.mcap_path, cut):
        rec = read_recording(path)
        whole = aligned_series(rec, [*METRICS_SERIES, *OPTIONAL])
        stream = SeriesStream(path, METRICS_SERIES, optional=OPTIONAL, chunk_ticks=chunk_ticks)
        chunks = list(stream)
        assert [len(c["t"]) for c in chunks[:-1]] == [chunk_ticks] * (len(chunks) - 1)
        assert stream.names == list(whole) and all(list(c) == list(whole) for c in chunks)
        for name, a in whole.items():
            b = np.concatenate([c[name] for c in chunks])
            assert b.dtype == a.dtype and np.array_equal(b, a, equal_nan=a.dtype.kind == "f"), name
        assert (stream.info.complete, stream.info.problem, stream.info.metadata) == \
            (rec.complete, rec.problem, rec.metadata)
        # four topics of chunk_ticks messages, plus what one 100 ms chunk of the file (100 ticks) adds
        assert stream.peak_buffered <= 4 * (chunk_ticks + max(1, chunk_ticks // 4) + 100), stream.peak_buffered
    assert not stream.info.complete


def test_metrics_streamed_from_the_mcap_equal_the_metrics_file_bit_for_bit(episodes) -> None:
    """Fed to EpisodeMetrics in the runner's chunks, the recording gives every value of the metrics file
    exactly (the tolerance of the whole-series recomputation above is not needed)."""
    for variant, episode in episodes.items():
        written = json.loads(episode.metrics_path.read_text())
        stream = SeriesStream(episode.mcap_path, METRICS_SERIES, optional=["safety_distance_t"])
        acc = None
        for chunk in stream:
            acc = acc or EpisodeMetrics(**metrics_params(stream.info))
            acc.add(chunk)
        again = json.loads(json.dumps(json_ready(acc.result())))
        assert again == {k: written[k] for k in again}, variant


def test_a_stream_missing_a_series_names_it(episode, monkeypatch, tmp_path) -> None:
    from nscbf import recording

    monkeypatch.setitem(recording.SERIES, "nonexistent", ("/truth", "nowhere"))
    with pytest.raises(RecordingError, match=r"has no nonexistent \(/truth.nowhere\)"):
        list(SeriesStream(episode.mcap_path, ["q", "nonexistent"]))
    early = tmp_path / "early.mcap.partial"  # cut inside the meshes, before any tick
    early.write_bytes(episode.mcap_path.read_bytes()[:200_000])
    with pytest.raises(RecordingError, match="early.mcap.partial: no /joint_states, /truth messages, no tick to "
                                             "read; the file ends inside a record"):
        list(SeriesStream(early, ["q"]))
    stream = SeriesStream(episode.mcap_path, ["q"], optional=["nonexistent", "fallback_ticks"])
    next(iter(stream))
    assert stream.names == ["t", "q", "fallback_ticks"]  # an optional one is left out


@pytest.mark.parametrize("content", [b"", b"\x89MC", b"not an mcap file at all, just text\n" * 10])
def test_a_file_that_is_not_mcap_is_an_error_naming_it(tmp_path, content) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    with pytest.raises(RecordingError, match="bad.mcap: not an MCAP file"):
        read_recording(bad)


def test_a_missing_file_is_an_error_naming_it(tmp_path) -> None:
    with pytest.raises(RecordingError, match="none.mcap: cannot open"):
        read_recording(tmp_path / "none.mcap")


def test_a_runner_recording_is_self_contained_and_every_channel_foxglove_readable(episode) -> None:
    """The URDF and the scenario are attachments (byte for byte), the metrics are the last message on
    /metrics, and every schema (protobuf and the JSON one of /metrics) passes Foxglove's readers' rules."""
    from mcap.reader import make_reader
    from test_recording import assert_foxglove_readable

    counts = assert_foxglove_readable(episode.mcap_path)
    assert counts["/metrics"] == 1 and counts["/truth"] == counts["/safety"] == episode.metrics["steps"]
    scenario = Path(episode.metrics["scenario_file"])
    with open(episode.mcap_path, "rb") as f:
        reader = make_reader(f)
        attachments = {a.name: (a.media_type, a.data) for a in reader.iter_attachments()}
        (last,) = list(reader.iter_messages(topics=["/metrics"]))
        end = reader.get_summary().statistics.message_end_time
    assert attachments == {"panda.urdf": ("application/xml", (REPO / "models" / "panda.urdf").read_bytes()),
                           scenario.name: ("application/toml", scenario.read_bytes())}
    assert last[2].log_time == end
    written = json.loads(episode.metrics_path.read_text())
    message = json.loads(last[2].data)
    assert message["qp_active_intervals"] == [{"start": a, "end": b} for a, b in written["qp_active_intervals"]]
    for key in set(written) - {"qp_active_intervals"} - DEVIATION_KEYS:
        assert message[key] == written[key], key


def test_the_3d_view_gets_the_panda_meshes_table_and_boxes_once(episode) -> None:
    """/models holds one SceneUpdate at t = 0: every link's visual mesh (the files of models/meshes/panda,
    embedded byte for byte) frame-locked to its /tf frame, the fingers in panda_hand, the table and the
    scenario's boxes in their frames."""
    import tomllib

    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap.reader import make_reader

    with open(episode.mcap_path, "rb") as f:
        reader = make_reader(f)
        (item,) = list(reader.iter_messages(topics=["/models"]))
        tf_frames = {tr.child_frame_id for _, _, m in reader.iter_messages(topics=["/tf"])
                     for tr in FrameTransforms.FromString(m.data).transforms} | {"world"}
    assert item[2].log_time == 0
    update = SceneUpdate.FromString(item[2].data)
    entities = {e.id: e for e in update.entities}
    meshes = REPO / "models" / "meshes" / "panda"
    for i in range(8):
        (model,) = entities[f"mesh/panda_link{i}"].models
        assert entities[f"mesh/panda_link{i}"].frame_id == f"panda_link{i}"
        assert model.media_type == "model/vnd.collada+xml" and model.data == (meshes / f"link{i}.dae").read_bytes()
    for finger in ("mesh/panda_leftfinger", "mesh/panda_rightfinger"):
        assert entities[finger].frame_id == "panda_hand"
        assert entities[finger].models[0].data == (meshes / "finger.dae").read_bytes()
    doc = tomllib.loads((REPO / "scenarios" / "join_boxes.toml").read_text())
    boxes = {f"box/{b['name']}" for b in doc["scene"]["boxes"]}
    assert boxes | {"table"} <= set(entities)
    for e in entities.values():
        assert e.frame_locked and e.frame_id in tf_frames, e.id
        assert e.lifetime.ToNanoseconds() == 0
    assert (meshes / "LICENSE").read_text().lstrip().startswith("Apache License")
