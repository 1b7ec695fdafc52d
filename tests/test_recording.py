"""The MCAP recording, decoded with the PyPI `mcap` reader and the `protobuf` runtime from the descriptors
stored in the file (independent of the Rust writer): every schema against the rules of Foxglove's readers,
channels, times, frames, scene geometry, colours, metadata, and a killed run. The controller is stepped open loop along a scripted joint motion with a head approaching
the elbow, so that every signal moves."""

import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Metadata
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

import nscbf
from nscbf import _native
from nscbf.recording import read_recording

import foxglove_rules

DT = 1e-3
TICKS = 150
VISUAL_EVERY = 10
HEAD_RADIUS = 0.1
METADATA = {
    "scenario": {"file": "scenarios/x.toml", "name": "x", "toml": "[task]\nduration = 0.15\n", "seed": "3"},
    "run": {"variant": "ns_qp", "nscbf": nscbf.__version__},
}
PROTOBUF_TOPICS = {"/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate", "/models": "foxglove.SceneUpdate",
                   "/log": "foxglove.Log",
                   "/joint_states": "foxglove.JointStates", "/controller": "nscbf.NominalTelemetry",
                   "/safety": "nscbf.SafetyTelemetry", "/truth": "nscbf.Truth"}


def ns(t: float) -> int:
    return round(t * 1e9)


def quat_wxyz(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion [w, x, y, z] (Shepperd's method)."""
    tr = np.trace(r)
    i = int(np.argmax([tr, r[0, 0], r[1, 1], r[2, 2]]))
    if i == 0:
        w = math.sqrt(1.0 + tr) / 2
        q = [w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)]
    else:
        a, b, c = [(0, 1, 2), (1, 2, 0), (2, 0, 1)][i - 1]
        s = math.sqrt(1.0 + r[a, a] - r[b, b] - r[c, c]) * 2
        v = [0.0, 0.0, 0.0]
        v[a] = s / 4
        v[b] = (r[b, a] + r[a, b]) / s
        v[c] = (r[c, a] + r[a, c]) / s
        q = [(r[c, b] - r[b, c]) / s, *v]
    return np.array(q) / np.linalg.norm(q)


def rot_xyzw(q) -> np.ndarray:
    """A protobuf Quaternion (x, y, z, w) -> rotation matrix."""
    return quat_matrix(q.w, q.x, q.y, q.z)


#: What is only drawn (/tf, the moving /scene entities) keeps 12 mantissa bits: a relative error <= 2^-13
#: (docs/recording.md).
DRAWN_REL = 2.0 ** -13


def quat_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    assert abs(n - 1) <= DRAWN_REL, "unit quaternion"  # /tf and /scene poses: rounded (drawn only)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def vec(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z])


def documented_color(h: float) -> tuple[float, float, float, float]:
    """docs/recording.md's colour map, written again here from the table (h_green = 0.5 m/s)."""
    if h is None or not math.isfinite(h):
        return (0.5, 0.5, 0.5, 1.0)
    if h < 0:
        return (1.0, 0.0, 0.0, 1.0)
    s = min(h / 0.5, 1.0)
    return (1.0 - s, 1.0 - 0.2 * s, 0.0, 1.0)


@pytest.fixture(scope="module")
def episode(model, tmp_path_factory):
    """Records TICKS ticks and returns what was fed in, per tick, beside the file's path."""
    path = tmp_path_factory.mktemp("rec") / "episode.mcap"
    controller = nscbf.Controller(model, {}, DT)
    q0 = model.q_mid.copy()
    pose0 = model.pose(q0)
    ref_pos, ref_quat = pose0[:3, 3].copy(), quat_wxyz(pose0[:3, :3])
    elbow = model.frame_pose(q0, "panda_link4")[:3, 3]
    head_start = elbow + np.array([0.6, 0.3, 0.1])
    # The head ends a tenth of the way out, inside the safety margins: h takes both signs.
    head_vel = (elbow - head_start) / (TICKS * DT) * 0.9
    fed = {"q": [], "qd": [], "tau": [], "head": [], "truth": [], "telemetry": []}
    controller.reset(q0)
    n_links = len(model.capsules())
    with nscbf.Recorder(str(path), model, METADATA) as rec:
        rec.log_static_scene(0.0, [], [])  # /models: here the capsules alone
        rec.log(0.0, "info", "episode start")
        for k in range(TICKS):
            t = k * DT
            phase = 2 * math.pi * k / TICKS
            q = q0 + 0.2 * math.sin(phase) * np.linspace(1.0, 0.4, 7)
            qd = 0.2 * math.cos(phase) * 2 * math.pi / (TICKS * DT) * np.linspace(1.0, 0.4, 7)
            head = head_start + head_vel * t
            obstacles = np.array([[*head, *head_vel, HEAD_RADIUS]])
            tau = controller.step(t, q, qd, ref_pos, ref_quat, np.zeros(3), np.zeros(3), obstacles)
            rec.record_tick(t, controller, q, qd, obstacles, ref_pos, ref_quat, k % VISUAL_EVERY == 0)
            truth = {"centre": np.linspace(0.2, 0.9, n_links) + t, "closing": -np.linspace(0.1, 0.3, n_links) * k,
                     "h": np.linspace(-1, 1, n_links) * t, "link_radius": np.linspace(0.05, 0.09, n_links),
                     "part_radius": np.full(n_links, 0.1 + 1e-3 * k)}
            truth["h"][0] = np.nan  # a value that does not exist this tick
            truth["surface"] = truth["centre"] - truth["part_radius"] - truth["link_radius"]
            rec.record_truth(t, truth["centre"], truth["closing"], truth["h"], k % 3, q[:3] + 1,
                             np.array([1.0, 0, 0, 0]), ref_pos, ref_quat, link_radius=truth["link_radius"],
                             part_radius=truth["part_radius"])
            if k == TICKS // 2:
                rec.log(t, "warning", "half way")
            for key, v in (("q", q), ("qd", qd), ("tau", tau.copy()), ("head", head), ("truth", truth)):
                fed[key].append(v)
            fed["telemetry"].append(controller.telemetry())
        rec.log((TICKS - 1) * DT, "info", "episode end")
    return path, fed, ref_pos, ref_quat


class JsonDecoderFactory(McapDecoderFactory):
    """Parses messages of encoding "json" whose schema encoding is "jsonschema"."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding == "json" and schema is not None and schema.encoding == "jsonschema":
            return json.loads
        return None


def read_all(path):
    """{topic: [(schema, channel, message, decoded)]} with protobuf decoded, JSON parsed."""
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((schema, channel, message, decoded))
    return out


def test_every_channel_is_present_with_its_schema_and_message_count(episode):
    path, _, _, _ = episode
    topics = read_all(path)
    assert set(topics) == set(PROTOBUF_TOPICS)
    for topic, name in PROTOBUF_TOPICS.items():
        schema, channel = topics[topic][0][:2]
        assert (channel.message_encoding, schema.encoding, schema.name) == ("protobuf", "protobuf", name)
    for topic in ("/joint_states", "/controller", "/safety", "/truth"):
        assert len(topics[topic]) == TICKS, topic
    for topic in ("/tf", "/scene"):
        assert len(topics[topic]) == TICKS // VISUAL_EVERY, topic
    assert [m[3].message for m in topics["/log"]] == ["episode start", "half way", "episode end"]
    assert [m[3].level for m in topics["/log"]] == [2, 3, 2]  # foxglove.Log.Level INFO, WARNING, INFO
    assert all(m[3].name == "nscbf" for m in topics["/log"])


def test_log_times_are_the_simulation_times_and_equal_the_message_timestamps(episode):
    path, _, _, _ = episode
    topics = read_all(path)
    ticks = {ns(k * DT) for k in range(TICKS)}
    for topic, items in topics.items():
        for _, _, message, decoded in items:
            assert message.log_time == message.publish_time, topic
            assert message.log_time in ticks, (topic, message.log_time)
            if topic == "/tf":
                stamps = {tr.timestamp.ToNanoseconds() for tr in decoded.transforms}
            elif topic in ("/scene", "/models"):
                stamps = {e.timestamp.ToNanoseconds() for e in decoded.entities}
            elif topic == "/log":
                stamps = {decoded.timestamp.ToNanoseconds()}
            else:  # the 1 kHz channels: the log time is the tick's time, not repeated in the message
                assert not decoded.HasField("timestamp"), topic
                continue
            assert stamps == {message.log_time}, topic
    for k, (_, _, message, _) in enumerate(topics["/joint_states"]):
        assert message.log_time == ns(k * DT)
    for j, (_, _, message, _) in enumerate(topics["/tf"]):
        assert message.log_time == ns(j * VISUAL_EVERY * DT)


def test_every_schema_passes_foxglove_rules_and_every_message_decodes_whole(episode):
    """Each channel's schema alone (as Foxglove loads it) decodes every message, with no byte unread: the
    message re-encodes to exactly the bytes in the file."""
    path, _, _, _ = episode
    assert_foxglove_readable(path)


def assert_foxglove_readable(path) -> dict[str, int]:
    """Checks every schema of the file against foxglove_rules and decodes every message with it; returns
    the message count per topic."""
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        classes = {}
        for sid, schema in reader.get_summary().schemas.items():
            if schema.encoding == "protobuf":
                classes[sid] = foxglove_rules.protobuf_message_class(schema.name, schema.data)
            else:
                assert schema.encoding == "jsonschema", (schema.name, schema.encoding)
                assert foxglove_rules.json_schema_problems(json.loads(schema.data)) == [], schema.name
                classes[sid] = None
        for schema, channel, message in reader.iter_messages():
            if classes[schema.id] is None:
                assert isinstance(json.loads(message.data), dict), channel.topic
            else:
                decoded = classes[schema.id].FromString(message.data)
                assert decoded.SerializeToString() == message.data, channel.topic
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def test_the_rules_checker_rejects_what_foxglove_rejects():
    good = {"type": "object", "properties": {
        "a": {"type": "number"}, "b": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string"}, "h": {"type": "number"}}}}}}
    assert foxglove_rules.json_schema_problems(good) == []
    bad = [{"type": "object"},  # no properties
           {"type": "object", "properties": {"h": {"type": ["number", "null"]}}},
           {"type": "object", "properties": {"h": {"$ref": "#/$defs/x"}}},
           {"type": "object", "properties": {"rho": {"type": "array", "items": {"type": "array", "items": {}}}}},
           {"type": "object", "properties": {"x": {"type": "null"}}}]
    for schema in bad:
        assert foxglove_rules.json_schema_problems(schema), schema
    from google.protobuf import descriptor_pb2
    lonely = descriptor_pb2.FileDescriptorSet()
    lonely.file.add(name="x.proto", package="x", dependency=["google/protobuf/timestamp.proto"])
    with pytest.raises(Exception):  # an import that is not in the set
        foxglove_rules.protobuf_message_class("x.X", lonely.SerializeToString())


def test_messages_carry_what_the_controller_computed(episode, model):
    path, fed, _, _ = episode
    topics = read_all(path)
    links = [c["link"] for c in model.capsules()]

    kept = _native.PLOT_MANTISSA_BITS
    drop = 23 - kept

    def f32(v):  # plot-only fields: single precision rounded to `kept` mantissa bits, to nearest (docs/recording.md)
        bits = np.asarray(v, dtype=np.float32).view(np.uint32)
        out = ((bits + np.uint32(1 << (drop - 1))) & ~np.uint32((1 << drop) - 1)).view(np.float32)
        return float(out) if out.ndim == 0 else out

    # the rule itself: a tie rounds up, anything below it down
    assert f32(1.0 + 2.0 ** -(kept + 1)) == 1.0 + 2.0 ** -kept and f32(1.0 + 2.0 ** -(kept + 2)) == 1.0

    for k in range(TICKS):
        js = topics["/joint_states"][k][3]
        assert [j.name for j in js.joints] == model.joint_names
        # doubles: exact
        assert [j.position for j in js.joints] == fed["q"][k].tolist()
        assert [j.velocity for j in js.joints] == fed["qd"][k].tolist()
        assert [j.effort for j in js.joints] == [f32(v) for v in fed["tau"][k]]  # plot-only
        tel = fed["telemetry"][k]
        c = topics["/controller"][k][3]
        for key in ("q_mid_dist", "z_dq", "v_n"):
            assert getattr(c, key) == f32(tel[key]), key
        assert (c.k_n, c.d_n) == (tel["k_n"], tel["d_n"])  # metric inputs: exact
        assert list(c.tau_task) == [f32(v) for v in tel["tau_task"]]
        assert c.torque_saturated == tel["torque_saturated"] and c.rate_limited == tel["rate_limited"]
        s = topics["/safety"][k][3]
        assert [link.name for link in s.links] == links
        np.testing.assert_array_equal([link.h for link in s.links], f32(tel["h"]))
        np.testing.assert_array_equal([link.obstacle for link in s.links], tel["obstacle"])
        assert s.h_min == tel["h_min"] and s.tank == tel["tank"]
        assert (s.dk_n, s.dd_n) == (tel["dk_n"], tel["dd_n"])  # metric inputs: exact
        # plot-only: their exact values are k_n + dk_n and d_n + dd_n, from the doubles above
        assert (s.k_applied, s.d_applied) == (f32(tel["k_applied"]), f32(tel["d_applied"]))
        assert (tel["k_applied"], tel["d_applied"]) == (c.k_n + s.dk_n, c.d_n + s.dd_n)
        assert (s.qp_active, s.infeasible) == (tel["qp_active"], tel["infeasible"])
        (o,) = s.obstacles
        assert o.name == "obstacle_0" and o.radius == f32(HEAD_RADIUS)
        assert [o.position.x, o.position.y, o.position.z] == [f32(v) for v in fed["head"][k]]
        tr, want = topics["/truth"][k][3], fed["truth"][k]
        assert [link.name for link in tr.links] == links
        for key in ("centre", "closing", "link_radius", "part_radius"):
            assert [getattr(link, key) for link in tr.links] == want[key].tolist(), key
        np.testing.assert_array_equal([link.h for link in tr.links], f32(want["h"]))  # NaN kept
        assert tr.contacts == k % 3 and list(tr.tip_position) == (fed["q"][k][:3] + 1).tolist()


def test_tf_frames_are_the_urdf_links_and_compose_to_the_model_poses(episode, model):
    """/tf is drawn only: 12 mantissa bits (docs/recording.md); the chain of nine frames composes to 1 mm
    and 1e-3 in the rotation's entries."""
    path, fed, _, _ = episode
    links = model.link_names
    for j, (_, _, message, decoded) in enumerate(read_all(path)["/tf"]):
        children = [tr.child_frame_id for tr in decoded.transforms]
        parents = [tr.parent_frame_id for tr in decoded.transforms]
        assert children == links
        assert parents == ["world", *links[:-1]]
        world = {"world": np.eye(4)}
        for tr in decoded.transforms:
            t = np.eye(4)
            t[:3, :3] = rot_xyzw(tr.rotation)
            t[:3, 3] = vec(tr.translation)
            world[tr.child_frame_id] = world[tr.parent_frame_id] @ t
        expected = model.link_poses(fed["q"][j * VISUAL_EVERY])
        for i, name in enumerate(links):
            np.testing.assert_allclose(world[name], expected[i], atol=1e-3, err_msg=name)


def test_scene_draws_capsules_head_reference_and_coloured_clearance_lines(episode, model):
    path, fed, ref_pos, ref_quat = episode
    topics = read_all(path)
    safety = {ns(k * DT): fed["telemetry"][k] for k in range(TICKS)}
    capsules = model.capsules()
    # The capsules are fixed in their links: drawn once, on /models, not with every /scene message.
    ((_, _, _, static),) = topics["/models"]
    entities = {e.id: e for e in static.entities}
    assert list(entities) == [f"capsule/{c['name']}" for c in capsules]
    for c in capsules:
        e = entities[f"capsule/{c['name']}"]
        a, b, r = np.asarray(c["a"]), np.asarray(c["b"]), c["radius"]
        assert e.frame_id == c["link"] and e.frame_locked
        (cyl,) = e.cylinders
        length = np.linalg.norm(b - a)
        np.testing.assert_allclose([cyl.size.x, cyl.size.y, cyl.size.z], [2 * r, 2 * r, length], atol=1e-12)
        np.testing.assert_allclose(vec(cyl.pose.position), (a + b) / 2, atol=1e-12)
        np.testing.assert_allclose(rot_xyzw(cyl.pose.orientation)[:, 2], (b - a) / length, atol=1e-12)
        assert (cyl.bottom_scale, cyl.top_scale) == (1.0, 1.0)
        ends = sorted([tuple(vec(s.pose.position)) for s in e.spheres])
        assert ends == sorted([tuple(a), tuple(b)])
        assert all(s.size.x == pytest.approx(2 * r) for s in e.spheres)
    ids = ["obstacles", "reference", "clearances"]
    ref_rot = quat_matrix(*ref_quat)
    colours_seen = set()
    for j, (_, _, message, decoded) in enumerate(topics["/scene"]):
        entities = {e.id: e for e in decoded.entities}
        assert [e.id for e in decoded.entities] == ids
        k = j * VISUAL_EVERY
        (head,) = entities["obstacles"].spheres
        np.testing.assert_allclose(vec(head.pose.position), fed["head"][k], rtol=DRAWN_REL, atol=1e-12)
        assert head.size.x == pytest.approx(2 * HEAD_RADIUS)
        arrows = entities["reference"].arrows
        assert len(arrows) == 3
        for axis, arrow in enumerate(arrows):
            np.testing.assert_allclose(vec(arrow.pose.position), ref_pos, rtol=DRAWN_REL, atol=1e-12)
            np.testing.assert_allclose(rot_xyzw(arrow.pose.orientation)[:, 0], ref_rot[:, axis], atol=8 * DRAWN_REL)
        (line,) = entities["clearances"].lines
        assert line.type == 2  # LINE_LIST
        s = safety[message.log_time]
        pairs = [i for i, o in enumerate(s["obstacle"]) if o >= 0]
        assert len(line.points) == 2 * len(pairs) == len(line.colors)
        for n, i in enumerate(pairs):
            np.testing.assert_allclose(vec(line.points[2 * n]), fed["head"][k], rtol=DRAWN_REL, atol=1e-12)
            np.testing.assert_allclose(vec(line.points[2 * n + 1]), s["rho"][i], rtol=DRAWN_REL, atol=1e-12)
            for colour in line.colors[2 * n: 2 * n + 2]:
                got = (colour.r, colour.g, colour.b, colour.a)
                assert got == pytest.approx(documented_color(s["h"][i]), abs=DRAWN_REL)
                colours_seen.add("red" if s["h"][i] < 0 else "not red")
    assert colours_seen == {"red", "not red"}, "both sides of the colour map are exercised"


def test_metadata_records_are_stored(episode):
    path, _, _, _ = episode
    with open(path, "rb") as f:
        stored = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    assert stored == METADATA


def test_bad_arguments_raise_value_errors_naming_them(model, tmp_path):
    controller = nscbf.Controller(model, {}, DT)
    q = model.q_mid.copy()
    controller.reset(q)
    head = np.array([[0.6, 0.3, 0.5, 0, 0, 0, HEAD_RADIUS]])
    controller.step(0.0, q, np.zeros(7), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), head)
    rec = nscbf.Recorder(str(tmp_path / "bad.mcap"), model, {})
    args = dict(t=0.0, controller=controller, q=q, qd=np.zeros(7), obstacles=head, ref_position=np.zeros(3),
                ref_quat=np.array([1.0, 0, 0, 0]), visuals=True)
    for name, bad in [("q", np.zeros(6)), ("qd", np.full(7, np.nan)), ("obstacles", np.zeros((1, 6))),
                      ("ref_position", np.array([0, 0, np.inf])), ("ref_quat", np.zeros(4)), ("t", -1.0)]:
        with pytest.raises(ValueError, match=name if name != "t" else "time"):
            rec.record_tick(**{**args, name: bad})
    with pytest.raises(ValueError, match="/nope"):
        rec.log_json("/nope", 0.0, "{}")
    rec.register_json_channel("/x", "X", "{}")
    with pytest.raises(ValueError, match="/x"):
        rec.register_json_channel("/x", "X", "{}")
    with pytest.raises(ValueError, match="/x"):
        rec.log_json("/x", 0.0, "{not json")
    with pytest.raises(ValueError, match="level"):
        rec.log(0.0, "verbose", "no such level")
    rec.record_tick(**args)  # the good call still works after the rejected ones
    rec.close()
    rec.close()  # closing twice is harmless
    with pytest.raises(ValueError, match="closed"):
        rec.log(0.0, "info", "after close")
    with pytest.raises(ValueError, match="metadata"):
        nscbf.Recorder(str(tmp_path / "m.mcap"), model, {"scenario": {"seed": 3}})
    with pytest.raises(OSError, match="no-such-dir"):
        nscbf.Recorder(str(tmp_path / "no-such-dir" / "x.mcap"), model, {})
    # Only the accepted tick reached the file.
    topics = read_all(tmp_path / "bad.mcap")
    assert {t: len(v) for t, v in topics.items()} == {"/joint_states": 1, "/controller": 1, "/safety": 1,
                                                        "/tf": 1, "/scene": 1}


def test_two_recorders_in_one_process_keep_their_own_messages(model, tmp_path):
    a = nscbf.Recorder(str(tmp_path / "a.mcap"), model, {})
    b = nscbf.Recorder(str(tmp_path / "b.mcap"), model, {})
    for k in range(5):
        a.log(k * DT, "info", "a")
        b.log(k * DT, "info", "b")
        b.log(k * DT, "info", "b")
    a.close()
    b.close()
    for name, n in (("a", 5), ("b", 10)):
        logs = read_all(tmp_path / f"{name}.mcap")["/log"]
        assert [m[3].message for m in logs] == [name] * n


KILLED = textwrap.dedent("""
    import os, signal, sys
    import nscbf
    model = nscbf.RobotModel.from_urdf(sys.argv[1])
    # no timed flush: only the chunk size and the explicit flush put messages in the file
    rec = nscbf.Recorder(sys.argv[2], model, {"scenario": {"name": "killed"}}, flush_period_s=1e6)
    rec.register_json_channel("/pad", "Pad", '{"type": "object", "properties": {}}')
    flushed, total = int(sys.argv[3]), int(sys.argv[4])
    for i in range(total):
        rec.log_json("/pad", i * 1e-3, '{"i": %d, "pad": "%s"}' % (i, "x" * 200))
        if i + 1 == flushed:
            rec.flush()
    os.kill(os.getpid(), signal.SIGKILL)  # no close, no destructors, no atexit
""")


def linear_scan(path):
    """Every message a linear reader gets from a file that may end mid-record; and whether it ended cleanly."""
    out = []
    with open(path, "rb") as f:
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                out.append((channel.topic, message))
        except EndOfFile:
            return out, False
    return out, True


def test_a_killed_run_leaves_its_earlier_messages_readable(urdf_path, tmp_path):
    path = tmp_path / "killed.mcap"
    flushed, total = 300, 12000  # 12000 messages of ~240 bytes: several 1 MiB chunks, the last one open
    proc = subprocess.run([sys.executable, "-c", KILLED, str(urdf_path), str(path), str(flushed), str(total)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr  # it really died by SIGKILL
    data = path.read_bytes()
    assert not data.endswith(b"\x89MCAP0\r\n"), "a killed run has no footer"
    messages, clean = linear_scan(path)
    assert not clean
    truth = [m for topic, m in messages if topic == "/pad"]
    # Everything before the flush, plus every chunk completed after it, but not the open last chunk.
    assert flushed < len(truth) < total, len(truth)
    assert total - len(truth) <= 1024 * 1024 // 240 + 1
    for i, m in enumerate(truth):
        assert json.loads(m.data)["i"] == i, "a prefix, in order"
        assert m.log_time == ns(i * 1e-3)
    # The metadata written at creation survives too.
    metadata = []
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Metadata):
                    metadata.append((record.name, dict(record.metadata)))
        except EndOfFile:
            pass
    assert metadata == [("scenario", {"name": "killed"})]


def test_the_size_breakdown_counts_every_message_and_index_entry(episode):
    """python -m nscbf.recording_size's per-channel attribution: every message counted once, its bytes, and
    16 index bytes per message (plus a record header per chunk and channel)."""
    from nscbf.recording_size import INDEX_ENTRY, breakdown
    path, _, _, _ = episode
    topics = read_all(path)
    count, raw, packed, index = breakdown(path)
    assert dict(count) == {t: len(m) for t, m in topics.items()}
    assert dict(raw) == {t: sum(len(x[2].data) for x in m) for t, m in topics.items()}
    for t in topics:
        assert 0 < packed[t] and INDEX_ENTRY * count[t] < index[t] <= (INDEX_ENTRY + 15) * count[t], t


def test_the_size_accounting_places_every_byte_of_the_file_once(episode):
    """recording_size's accounting: the once-per-file parts and the per-episode-time parts sum to the file's
    size, every message index and message header is on the per-time side, the /models chunk on the once side."""
    from nscbf.recording_size import INDEX_HEADER, INDEX_ENTRY, accounting, breakdown
    path, _, _, _ = episode
    once, per_time = accounting(path)
    assert sum(once.values()) + sum(per_time.values()) == path.stat().st_size
    count, _, packed, index = breakdown(path)
    assert per_time["message indexes"] == sum(index.values()) - index.get("/models", 0)
    assert per_time["message record headers"] > 0 and per_time["chunk framing"] > 0
    for t in packed:
        if t != "/models":
            assert per_time[f"{t} messages"] == packed[t], t


def test_a_chunk_holds_each_channel_as_one_run_and_indexed_readers_get_time_order(episode):
    """The recorder groups a chunk's messages by channel (zstd packs a channel's run better than the ticks'
    interleaving): in every chunk each channel is one contiguous run in time order; the indexed reader
    (message indexes) still yields every message in log-time order."""
    import struct
    from mcap.reader import make_reader
    from nscbf.recording_size import RECORD_PREFIX, chunk_records, top_level_records
    path, _, _, _ = episode
    mixed = 0
    for op, _, body in top_level_records(path.read_bytes()):
        if op != 6:
            continue
        runs: list[int] = []
        times: dict[int, list[int]] = {}
        for iop, rec in chunk_records(body)[1]:
            if iop == 5:
                cid, _, log_time = struct.unpack_from("<HIQ", rec, RECORD_PREFIX)
                if not runs or runs[-1] != cid:
                    runs.append(cid)
                times.setdefault(cid, []).append(log_time)
        assert len(runs) == len(set(runs)), f"a channel in several runs: {runs}"
        assert all(t == sorted(t) for t in times.values())
        mixed += len(runs) > 1
    assert mixed > 0, "no chunk with several channels: the test shows nothing"
    with open(path, "rb") as f:
        log_times = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=True)]
    assert log_times == sorted(log_times) and len(log_times) == sum(len(m) for m in read_all(path).values())


def test_the_surface_distance_is_derived_bit_for_bit(episode):
    """/truth stores centre and the two radii, not the surface distance: the reader derives it, equal to the
    truth's own (centre - part_radius) - link_radius in every bit."""
    path, fed, _, _ = episode
    rec = read_recording(path)
    np.testing.assert_array_equal(rec["/truth"]["links.surface"], np.array([tr["surface"] for tr in fed["truth"]]))
