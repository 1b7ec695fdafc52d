"""foxglove/nscbf-layout.json is what nscbf.layout generates, and every topic, frame and message path in it
exists in a fresh recording (each plot path resolves to a number in the recorded messages, each name
filter to exactly one entry)."""

import json
import re

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from nscbf import runner, scenario
from nscbf.layout import DEFAULT_OUT, LINKS, layout_json
from test_readback import short_scenario
from test_recording import JsonDecoderFactory

PATH = re.compile(r'^(?P<topic>/[\w/]+)(?P<fields>(\.\w+(\[:\])?(\{\w+=="[^"]*"\})?)+)$')
STEP = re.compile(r'\.(?P<field>\w+)(?P<all>\[:\])?(\{(?P<key>\w+)=="(?P<value>[^"]*)"\})?')


def walk(node, out):
    """Every (kind, value) the layout refers to: plot paths, topics, frames."""
    if isinstance(node, dict):
        if node.get("panelType") == "Plot":
            out += [("path", p["value"]) for p in node["config"]["paths"]]
        elif node.get("panelType") == "ThreeDee":
            out += [("topic", t) for t in node["config"]["topics"]]
            out.append(("frame", node["config"]["followTf"]))
        elif node.get("panelType") == "Log":
            out.append(("topic", node["config"]["topicToRender"]))
        for v in node.values():
            walk(v, out)
    elif isinstance(node, list):
        for v in node:
            walk(v, out)
    return out


def resolve(message, fields: str):
    """Foxglove's message-path semantics for what the layout uses: .field, [:] over a repeated field, and
    {key=="value"} keeping the entries whose key equals value (the layout needs exactly one)."""
    value = message
    for step in STEP.finditer(fields):
        value = getattr(value, step["field"])
        if step["key"]:
            matches = [v for v in value if getattr(v, step["key"]) == step["value"]]
            assert len(matches) == 1, (fields, step["value"], len(matches))
            value = matches[0]
    return value


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("layout")
    res = runner.run_episode(scenario.load(short_scenario(folder, duration=1.2)), "ns_qp", folder, progress=False)
    assert res.error is None
    last, frames = {}, {"world"}
    with open(res.mcap_path, "rb") as f:
        for _, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()]).iter_decoded_messages():
            last[channel.topic] = decoded
            if channel.topic == "/tf":
                frames |= {t.child_frame_id for t in decoded.transforms}
    return res, last, frames


def test_the_layout_file_is_what_the_code_generates() -> None:
    assert DEFAULT_OUT.read_text() == layout_json(), "run python -m nscbf.layout"


def test_every_topic_frame_and_path_of_the_layout_exists_in_a_recording(recording) -> None:
    res, last, frames = recording
    refs = walk(json.loads(DEFAULT_OUT.read_text()), [])
    assert sum(kind == "path" for kind, _ in refs) >= 15
    for kind, value in refs:
        if kind == "topic":
            assert value in last, value
        elif kind == "frame":
            assert value in frames, value
        else:
            m = PATH.match(value)
            assert m, f"not a message path the checker reads: {value}"
            assert m["topic"] in last, value
            number = resolve(last[m["topic"]], m["fields"])
            assert isinstance(number, (int, float)) and not isinstance(number, bool), (value, number)
    assert LINKS == res.metrics["links"], "the layout's per-link plots name the recorded links"


def test_the_path_checker_rejects_what_does_not_exist(recording) -> None:
    _, last, _ = recording
    with pytest.raises(AttributeError):
        resolve(last["/safety"], ".h_minimum")
    with pytest.raises(AssertionError):
        resolve(last["/safety"], '.links[:]{name=="panda_link9"}.h')
