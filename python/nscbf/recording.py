"""Reads an nscbf MCAP recording back into numpy arrays, and rebuilds from it the per-tick series that
`nscbf.metrics.compute_metrics` takes, so that a recording's metrics can be recomputed from the file alone.

    rec = read_recording("recordings/join_boxes.mcap")
    rec["/safety"]["links.h"]       # (N, n_capsules), NaN where a capsule has no obstacle point
    rec["/safety"].time             # (N,) log time in s
    rec.metadata["run"]["variant"]  # MCAP metadata records
    rec.log                         # /log entries (time, level, message)
    metrics = compute_metrics(series_for_metrics(rec), **metrics_params(rec))

read_recording holds every message (about 1 GB per simulated minute at 1 kHz). For long recordings,
SeriesStream gives the same series chunk by chunk, holding about one chunk:

    stream = SeriesStream("recordings/join_boxes.mcap", METRICS_SERIES, optional=["safety_distance_t"])
    acc = None
    for chunk in stream:                       # SERIES_CHUNK ticks each
        acc = acc or EpisodeMetrics(**metrics_params(stream.info))
        acc.add(chunk)
    metrics = acc.result()                     # the metrics file's values, bit for bit

One linear pass over the file's records (`mcap.stream_reader.StreamReader`, the PyPI `mcap` reader),
the same for a finished file and for one whose writer was killed (no summary, no footer, last chunk cut):
the scan stops at the first record it cannot read and keeps everything before it (`Recording.complete`
tells which case it was, `Recording.problem` why the scan stopped). A file that is not MCAP at all is a
RecordingError. Protobuf channels are decoded with `mcap_protobuf` from the descriptors stored in the
file and flattened into columns (a repeated message field such as /safety's `links` gives one column
per subfield, "links.h", of shape (N, n_links)); JSON channels are decoded with `json`; `/log` becomes
LogEntry objects; /tf, /scene and /models are kept as times only.

Field names of the channels live in one table, SERIES, below.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from nscbf.errors import NscbfError
from nscbf.metrics import SERIES_CHUNK

#: Suffix of a recording being written: the runner renames <stem>.mcap.partial to <stem>.mcap once complete.
PARTIAL_SUFFIX = ".partial"

#: Column of every decoded topic: the tick's simulation time k * dt (s), k from the log time and dt from
#: the metadata record "metrics" (the runner's own time grid, bit for bit); log time / 1e9 without it.
TICK_TIME = "t"

#: Per-tick series name -> (topic, JSON path in the message; "a.b" for nested objects). The one place
#: that knows the channels' field names (docs/recording.md lists them).
SERIES: dict[str, tuple[str, str]] = {
    "t": ("/truth", TICK_TIME),
    "q": ("/joint_states", "joints.position"),
    "qd": ("/joint_states", "joints.velocity"),
    "tau": ("/joint_states", "joints.effort"),
    "tip_position": ("/truth", "tip_position"),
    "tip_quat": ("/truth", "tip_quat"),
    "ref_position": ("/truth", "ref_position"),
    "ref_quat": ("/truth", "ref_quat"),
    "surface": ("/truth", "links.surface"),
    "centre": ("/truth", "links.centre"),
    "closing": ("/truth", "links.closing"),
    "h": ("/truth", "links.h"),
    "truth_h_min": ("/truth", "h_min"),
    "contacts": ("/truth", "contacts"),
    "safety_distance_t": ("/truth", "links.safety_distance"),
    "ctrl_h_min": ("/safety", "h_min"),
    "qp_active": ("/safety", "qp_active"),
    "qp_infeasible": ("/safety", "infeasible"),
    "tank": ("/safety", "tank"),
    "dk_n": ("/safety", "dk_n"),
    "dd_n": ("/safety", "dd_n"),
    "k_applied": ("/safety", "k_applied"),
    "d_applied": ("/safety", "d_applied"),
    "torque_saturated": ("/controller", "torque_saturated"),
    "rate_limited": ("/controller", "rate_limited"),
    "speed_guarded": ("/controller", "speed_guarded"),
    "k_n": ("/controller", "k_n"),
    "d_n": ("/controller", "d_n"),
    "q_mid_dist": ("/controller", "q_mid_dist"),
    "demanding": ("/safety", "demanding_rows"),
    "fallback_ticks": ("/safety", "fallback_ticks"),
    "manipulability": ("/controller", "manipulability"),
}

#: Series the runner stores as booleans (the channel carries a count or a flag).
BOOLEAN_SERIES = frozenset({"qp_active", "qp_infeasible", "torque_saturated", "rate_limited", "speed_guarded",
                            "demanding"})

#: What `compute_metrics` reads (see nscbf.metrics).
METRICS_SERIES = ("t", "q", "qd", "tip_position", "tip_quat", "ref_position", "ref_quat", "surface", "centre",
                  "closing", "contacts", "ctrl_h_min", "qp_active", "qp_infeasible", "tank",
                  "torque_saturated", "rate_limited", "speed_guarded", "k_n", "d_n", "dk_n", "dd_n", "demanding", "fallback_ticks",
                  "manipulability")

#: Metadata record with compute_metrics' parameters: a_br, safety_distance (JSON list), q_mid (JSON list).
METRICS_RECORD = "metrics"

#: Protobuf topics kept as times only (geometry for the 3D view, costly to flatten, used by no series).
UNDECODED_PROTOBUF = ("/tf", "/scene", "/models")


class RecordingError(NscbfError, ValueError):
    """A file that cannot be read as an nscbf recording; the message names the file."""


@dataclass
class Topic:
    """One channel's messages in log-time order: `time` (s) and, for JSON channels, one array per field
    (nested objects flattened as "a.b"; numbers and null -> float arrays with NaN, per-capsule lists ->
    (N, n) arrays, strings -> str arrays)."""

    name: str
    schema: str
    encoding: str
    log_time_ns: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def time(self) -> np.ndarray:
        """Log time of each message (s)."""
        return self.log_time_ns / 1e9

    def __len__(self) -> int:
        return int(self.log_time_ns.size)

    def __getitem__(self, key: str) -> np.ndarray:
        try:
            return self.fields[key]
        except KeyError:
            raise KeyError(f"{self.name} has no field {key!r} (fields: {', '.join(sorted(self.fields))})") from None


@dataclass(frozen=True)
class LogEntry:
    """A /log message."""

    t: float
    level: str
    message: str
    name: str


@dataclass
class RecordingInfo:
    """What a recording says about itself: its metadata records, whether it is complete (False for a file
    without footer: a killed run) and, if not, where and why the scan stopped (`problem`)."""

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False
    problem: str | None = None

    @property
    def scenario(self) -> str:
        """The scenario's name (metadata), else the file name without a trailing -<variant>."""
        name = self.metadata.get("scenario", {}).get("name")
        if name:
            return name
        stem = self.path.stem
        variant = self.metadata.get("run", {}).get("variant")
        return stem[: -len(variant) - 1] if variant and stem.endswith(f"-{variant}") else stem

    @property
    def variant(self) -> str:
        """The controller variant (metadata), else the file name's -<variant> suffix, else "unknown"."""
        v = self.metadata.get("run", {}).get("variant")
        if v:
            return v
        stem = self.path.stem
        return next((s for s in ("ns_qp", "no_qp", "no_ns") if stem.endswith(f"-{s}")), "unknown")

    @property
    def links(self) -> list[str]:
        """Names of the capsules in the order of the /truth arrays."""
        raw = self.metadata.get("truth", {}).get("links")
        return list(json.loads(raw)) if raw else []


@dataclass
class Recording(RecordingInfo):
    """An MCAP recording read back whole: every channel's messages (`topics`) and the /log entries."""

    topics: dict[str, Topic] = field(default_factory=dict)
    log: list[LogEntry] = field(default_factory=list)

    def __getitem__(self, topic: str) -> Topic:
        try:
            return self.topics[topic]
        except KeyError:
            raise KeyError(f"{self.path}: no channel {topic} (channels: {', '.join(sorted(self.topics))})") from None


@dataclass
class Scan:
    """One linear pass over a file's records that keeps everything before the first record it cannot
    read (a killed run's cut tail): `problem` says why it stopped early, None when it reached the end."""

    path: Path
    problem: str | None = None
    seen: int = 0

    def records(self, f: Any) -> Iterator[Any]:
        """Every readable record in order; RecordingError if not even the first one is (not MCAP)."""
        records = StreamReader(f).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except EndOfFile:
                if self.seen == 0:
                    raise RecordingError(f"{self.path}: not an MCAP file (empty or shorter than its magic)") from None
                self.problem = f"the file ends inside a record after {self.seen} records (a killed run)"
                return
            except Exception as e:  # anything the reader raises on a cut or corrupt tail
                if self.seen == 0:
                    raise RecordingError(f"{self.path}: not an MCAP file ({type(e).__name__}: {e})") from None
                self.problem = f"unreadable after {self.seen} records: {type(e).__name__}: {e}"
                return
            self.seen += 1
            yield record


def _messages(info: RecordingInfo) -> Iterator[tuple[Channel, Schema | None, Message]]:
    """Every message of the file in file order with its channel and schema, one linear Scan that fills
    `info` as it goes (metadata when their records come: nscbf writes them before the first message;
    complete and problem at the end). RecordingError if the file cannot be opened or is not MCAP."""
    try:
        f = open(info.path, "rb")
    except OSError as e:
        raise RecordingError(f"{info.path}: cannot open: {e.strerror or e}") from None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    scan = Scan(info.path)
    with f:
        for record in scan.records(f):
            if isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is not None:  # its channel record was in the lost tail: cannot happen for a message before it
                    yield ch, schemas.get(ch.schema_id), record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Metadata):
                info.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Footer):
                info.complete = True
    info.problem = scan.problem


class ChannelDecoder:
    """Decodes the messages of one channel into columns (the module doc says how), optionally only the
    flattened fields in `keys` (decoding what nobody reads is most of a read's cost)."""

    def __init__(self, path: Path, channel: Channel, schema: Schema | None, factory: DecoderFactory,
                 keys: frozenset[str] | None = None) -> None:
        self.path, self.topic, self.encoding = path, channel.topic, channel.message_encoding
        self.schema_name = schema.name if schema else ""
        self.decode: Any = None
        self.plan: list[_Step] | None = None  # planned at the first message (its descriptor)
        if self.encoding == "protobuf" and self.topic not in UNDECODED_PROTOBUF:
            self.decode = factory.decoder_for(self.encoding, schema)
            if self.decode is None:
                raise RecordingError(f"{path}: {self.topic}: no protobuf schema to decode it with")
        self.keys = keys

    def _decoded(self, msgs: list[Message]) -> list[Any]:
        try:
            return [self.decode(m.data) for m in msgs]
        except Exception as e:  # the protobuf runtime's DecodeError and friends
            raise RecordingError(f"{self.path}: {self.topic}: undecodable message ({type(e).__name__}: {e})") from None

    def columns(self, msgs: list[Message], log_time_ns: np.ndarray, dt: float | None) -> dict[str, np.ndarray]:
        """One array per field over msgs (in log-time order, log_time_ns theirs), the derived columns and
        TICK_TIME; the /log channel gives none (see log_entries)."""
        fields: dict[str, np.ndarray] = {}
        if self.encoding == "json":
            fields = _columns(_decode_json(self.path, self.topic, msgs))
        elif self.decode is not None and self.topic != "/log":
            decoded = self._decoded(msgs)
            if decoded:
                if self.plan is None:
                    self.plan = _plan(decoded[0].DESCRIPTOR, self.keys)
                fields = {k: _array(v) for k, v in _flat_columns(decoded, self.plan).items()}
        _derive(self.topic, fields)
        fields[TICK_TIME] = _tick_time(log_time_ns, dt)
        return fields

    def log_entries(self, msgs: list[Message]) -> list[LogEntry]:
        return [LogEntry(m.log_time / 1e9, _enum_name(d, "level"), d.message, d.name)
                for m, d in zip(msgs, self._decoded(msgs))]


def read_recording(path: str | Path) -> Recording:
    """Reads every record of an MCAP file (see the module doc); RecordingError if it is not one. It holds
    every message: for long recordings, SeriesStream reads the series chunk by chunk."""
    rec = Recording(Path(path))
    channels: dict[int, tuple[Channel, Schema | None]] = {}
    messages: dict[int, list[Message]] = defaultdict(list)
    for ch, schema, msg in _messages(rec):
        channels[ch.id] = ch, schema
        messages[ch.id].append(msg)
    factory = DecoderFactory()
    dt = _metadata_dt(rec.metadata)
    for cid, msgs in messages.items():
        ch, schema = channels[cid]
        msgs.sort(key=lambda m: m.log_time)
        decoder = ChannelDecoder(rec.path, ch, schema, factory)
        topic = Topic(ch.topic, decoder.schema_name, ch.message_encoding,
                      np.array([m.log_time for m in msgs], dtype=np.int64))
        topic.fields = decoder.columns(msgs, topic.log_time_ns, dt)
        if ch.topic == "/log" and decoder.decode is not None:
            rec.log.extend(decoder.log_entries(msgs))
        rec.topics[ch.topic] = topic
    rec.log.sort(key=lambda e: e.t)
    return rec


def _tick_time(log_time_ns: np.ndarray, dt: float | None) -> np.ndarray:
    """TICK_TIME of messages: k * dt with k the log time's tick, or log time / 1e9 without dt."""
    return np.rint(log_time_ns / (dt * 1e9)) * dt if dt else log_time_ns / 1e9


def _derive(topic: str, f: dict[str, np.ndarray]) -> None:
    """Adds the columns a recording gives exactly but does not store (docs/recording.md, What is derivable
    from what): /truth's surface distance, (centre - part_radius) - link_radius in the order the truth
    computes it, so bit for bit. Recordings that stored it keep theirs."""
    if topic == "/truth" and "links.surface" not in f and {"links.centre", "links.part_radius"} <= f.keys():
        f["links.surface"] = (f["links.centre"] - f["links.part_radius"]) - f["links.link_radius"]


#: What the derived columns (_derive) are computed from, per topic and column.
DERIVED_FROM = {("/truth", "links.surface"): ("links.centre", "links.part_radius", "links.link_radius")}


def _metadata_dt(metadata: dict[str, dict[str, str]]) -> float | None:
    try:
        dt = float(metadata.get(METRICS_RECORD, {})["dt"])
    except (KeyError, ValueError):
        return None
    return dt if dt > 0 and np.isfinite(dt) else None


# ---- protobuf messages flattened into columns -------------------------------------------------------
#
# A message becomes a flat dict: every field, set or not (proto3 omits zeros on the wire); a singular
# message field's subfields as "a.b"; a repeated message field as one list per subfield ("links.h" ->
# [h of each link]); repeated scalars as lists; google.protobuf.Timestamp as integer ns. How a message
# type is walked is planned once per channel (ChannelDecoder.plan).

#: One step of a plan: (kind, field name, sub-plan). Kinds: "value", "list" (repeated scalar),
#: "stamp" (Timestamp), "message" (singular message field), "rows" (repeated message field).
_Step = tuple[str, str, list]


def _plan(desc: Any, keys: frozenset[str] | None) -> list[_Step]:
    """The steps that flatten a message of this descriptor, only into `keys` if given (None: all)."""
    plan: list[_Step] = []
    for f in desc.fields:
        if f.message_type is None or f.message_type.full_name == "google.protobuf.Timestamp":
            if keys is not None and f.name not in keys:
                continue
            if f.message_type is not None:
                if not _is_repeated(f):
                    plan.append(("stamp", f.name, []))
            else:
                plan.append(("list" if _is_repeated(f) else "value", f.name, []))
            continue
        inner = None if keys is None else frozenset(k[len(f.name) + 1:] for k in keys if k.startswith(f.name + "."))
        if inner is not None and not inner:
            continue
        plan.append(("rows" if _is_repeated(f) else "message", f.name, _plan(f.message_type, inner)))
    return plan


def _plan_keys(plan: list[_Step]) -> list[str]:
    """The keys a plan gives."""
    out: list[str] = []
    for kind, name, sub in plan:
        out.extend([name] if kind in ("value", "list", "stamp") else [f"{name}.{k}" for k in _plan_keys(sub)])
    return out


def _proto_dict(msg: Any, plan: list[_Step]) -> dict[str, Any]:
    """One message flattened (see above)."""
    out: dict[str, Any] = {}
    for kind, name, sub in plan:
        value = getattr(msg, name)
        if kind == "value":
            out[name] = value
        elif kind == "list":
            out[name] = list(value)
        elif kind == "stamp":
            out[name] = value.seconds * 1_000_000_000 + value.nanos
        elif kind == "message":
            for k, v in _proto_dict(value, sub).items():
                out[f"{name}.{k}"] = v
        elif all(step[0] == "value" for step in sub):  # rows of scalars: straight to one list per subfield
            for _, k, _ in sub:
                out[f"{name}.{k}"] = [getattr(v, k) for v in value]
        else:
            rows = [_proto_dict(v, sub) for v in value]
            for k in _plan_keys(sub):
                out[f"{name}.{k}"] = [r[k] for r in rows]
    return out


def _flat_columns(msgs: list[Any], plan: list[_Step]) -> dict[str, list[Any]]:
    """Per flattened key, its values over the messages."""
    rows = [_proto_dict(m, plan) for m in msgs]
    return {k: [r[k] for r in rows] for k in _plan_keys(plan)}


def _is_repeated(f: Any) -> bool:
    # protobuf >= 5 has is_repeated; label is the older spelling
    return bool(f.is_repeated) if hasattr(f, "is_repeated") else f.label == f.LABEL_REPEATED


def _enum_name(msg: Any, field_name: str) -> str:
    value = getattr(msg, field_name)
    enum = msg.DESCRIPTOR.fields_by_name[field_name].enum_type.values_by_number.get(value)
    return enum.name if enum is not None else str(value)


def _decode_json(path: Path, topic: str, msgs: list[Message]) -> list[dict[str, Any]]:
    out = []
    for m in msgs:
        try:
            out.append(json.loads(m.data))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise RecordingError(f"{path}: {topic} at t = {m.log_time / 1e9:.3f} s: not JSON ({e})") from None
    return out


def _flatten(doc: dict[str, Any], prefix: str, out: dict[str, Any]) -> None:
    for k, v in doc.items():
        if isinstance(v, dict):
            _flatten(v, f"{prefix}{k}.", out)
        else:
            out[f"{prefix}{k}"] = v


def _columns(docs: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Per field, one array over the messages (a field missing in a message counts as null)."""
    rows = []
    for d in docs:
        flat: dict[str, Any] = {}
        _flatten(d, "", flat)
        rows.append(flat)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    return {k: _array([r.get(k) for r in rows]) for k in keys}


def _array(values: list[Any]) -> np.ndarray:
    """Numbers, bools, strings and rectangular lists of them as a typed array; null -> NaN; anything
    ragged as an object array."""
    try:
        a = np.asarray(values)
    except ValueError:  # ragged
        a = np.empty(len(values), dtype=object)
        a[:] = values
        return a
    if a.dtype == object:
        try:
            return np.array(values, dtype=float)
        except (TypeError, ValueError):
            return a
    return a


# ---- series for the metrics -----------------------------------------------------------------------

def _sources(path: Path, names: Iterable[str], optional: Iterable[str],
             fields_of: Callable[[str], Iterable[str] | None]) -> dict[str, tuple[str, str]]:
    """Series name -> (topic, key) for "t", the names and the optional names the recording has (fields_of:
    a topic's column names, None without the topic); RecordingError naming the topic and field of each
    series it lacks, unless optional."""
    required = list(dict.fromkeys(["t", *names]))
    sources: dict[str, tuple[str, str]] = {}
    missing = []
    for n in dict.fromkeys([*required, *optional]):
        topic, key = SERIES[n]
        fields = fields_of(topic)
        if fields is not None and key in fields:
            sources[n] = (topic, key)
        elif n in required:
            missing.append(f"{n} ({topic}.{key})")
    if missing:
        raise RecordingError(f"{path}: the recording has no {', '.join(missing)}")
    return sources


def _common_ticks(log_times: Iterable[np.ndarray]) -> np.ndarray:
    """The log times present in every topic (each array sorted, without repeats)."""
    common: np.ndarray | None = None
    for lt in log_times:
        common = lt if common is None else np.intersect1d(common, lt, assume_unique=True)
    return common if common is not None else np.zeros(0, dtype=np.int64)


def _pick(sources: dict[str, tuple[str, str]], topics: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]],
          common: np.ndarray) -> dict[str, np.ndarray]:
    """The series at the ticks `common`, from each topic's (log times, columns)."""
    out: dict[str, np.ndarray] = {}
    for n, (topic, key) in sources.items():
        log_time_ns, fields = topics[topic]
        a = fields[key][np.searchsorted(log_time_ns, common)]
        out[n] = a.astype(bool) if n in BOOLEAN_SERIES else a
    return out


def aligned_series(rec: Recording, names: Iterable[str], *, missing_ok: bool = False) -> dict[str, np.ndarray]:
    """The named SERIES at the ticks present in every topic they come from (a killed run may end in
    the middle of a tick), row i at time series["t"][i]. Raises RecordingError naming the topic and
    field of a series the recording lacks, unless missing_ok (then it is left out)."""
    names = list(names)
    sources = _sources(rec.path, [] if missing_ok else names, names,
                       lambda tp: rec.topics[tp].fields if tp in rec.topics else None)
    topics = {tp: (rec[tp].log_time_ns, rec[tp].fields) for tp in sorted({tp for tp, _ in sources.values()})}
    return _pick(sources, topics, _common_ticks(lt for lt, _ in topics.values()))


#: Messages of one topic after which SeriesStream counts a topic not seen yet as absent: far more than a
#: file chunk holds per topic (100 ms: 100 messages of a 1 kHz channel).
PRESENCE_HORIZON = 10_000


class SeriesStream:
    """The named SERIES of a recording chunk by chunk, in one linear pass that holds only the messages of
    the chunk being put together: aligned_series(read_recording(path), names) without the whole file in
    memory (a 600 s recording is 2.4 million messages).

        stream = SeriesStream(path, METRICS_SERIES, optional=["safety_distance_t"])
        for chunk in stream:        # name -> array, chunk_ticks rows (the last chunk fewer)
            ...
        stream.info.complete, stream.info.problem, stream.names

    Row i of the concatenated chunks is row i of aligned_series: the ticks present in every topic the
    series come from, in log-time order. Chunks are the runner's (SERIES_CHUNK ticks from the first), so
    that metrics fed chunk by chunk add up in the runner's order: bit for bit its metrics file.
    `info` fills as the scan goes: its metadata before the first chunk (nscbf writes them before any
    message), complete and problem at the end. Which series the recording has (`names`) is settled at the
    first chunk once every topic of the series has come (the recorder groups a file chunk's messages by
    channel, so a topic's tick 0 can come after 100 ms of the other topics'); in a recording that lacks one,
    once a topic holds PRESENCE_HORIZON messages beyond the chunk: a topic with no message by then counts
    as absent (every nscbf channel of the series writes at tick 0). Messages of a topic must come in log-time order (a recorder writes them so); one that comes
    after its tick was given out is a RecordingError. `peak_buffered` (messages held at once) shows the memory
    bound: chunk_ticks plus what one file chunk (100 ms) holds, per topic, whatever the length."""

    def __init__(self, path: str | Path, names: Iterable[str], *, optional: Iterable[str] = (),
                 chunk_ticks: int = SERIES_CHUNK) -> None:
        if chunk_ticks < 1:
            raise ValueError(f"chunk_ticks must be >= 1, got {chunk_ticks}")
        self.info = RecordingInfo(Path(path))
        self.required = list(dict.fromkeys(["t", *names]))
        self.optional = [n for n in dict.fromkeys(optional) if n not in self.required]
        self.chunk_ticks = chunk_ticks
        self.names: list[str] | None = None  # the series present, once settled
        self.peak_buffered = 0
        # topic -> the fields to decode (with what derived ones are made of)
        self._keys: dict[str, set[str]] = defaultdict(set)
        for n in [*self.required, *self.optional]:
            topic, key = SERIES[n]
            if key != TICK_TIME:
                self._keys[topic].update([key, *DERIVED_FROM.get((topic, key), ())])
            else:
                self._keys[topic]  # noqa: B018 (the topic is read, for its times)

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        factory = DecoderFactory()
        buffers: dict[str, _Buffer] = {}
        self._sources: dict[str, tuple[str, str]] | None = None
        self._given_until = -1  # log time of the last tick given out
        check_every = max(1, self.chunk_ticks // 4)
        for ch, schema, msg in _messages(self.info):
            buf = buffers.get(ch.topic)
            if buf is None:
                if ch.topic not in self._keys or self._sources is not None:  # not wanted, or too late: absent
                    continue
                buf = buffers[ch.topic] = _Buffer(ChannelDecoder(self.info.path, ch, schema, factory,
                                                                 frozenset(self._keys[ch.topic])))
            if msg.log_time <= self._given_until:
                raise RecordingError(f"{self.info.path}: {ch.topic}: a message at t = {msg.log_time / 1e9:.6f} s "
                                     "comes after its tick was read (messages out of log-time order: "
                                     "read_recording reads such a file whole)")
            buf.append(msg)
            if len(buf) % check_every == 0 and all(len(b) >= self.chunk_ticks for b in buffers.values()) and (
                    self._sources is not None or buffers.keys() >= self._keys.keys()
                    or len(buf) >= self.chunk_ticks + PRESENCE_HORIZON):
                self.peak_buffered = max(self.peak_buffered, sum(len(b) for b in buffers.values()))
                yield from self._give(buffers, final=False)
        self.peak_buffered = max(self.peak_buffered, sum(len(b) for b in buffers.values()))
        yield from self._give(buffers, final=True)

    def _settle(self, buffers: dict[str, _Buffer]) -> dict[str, tuple[str, str]]:
        """Which series the recording has, from the topics seen so far and their first message's columns."""
        absent = sorted({SERIES[n][0] for n in self.required} - buffers.keys())
        if absent:
            cut = "" if self.info.complete else f"; {self.info.problem or 'no footer'}"
            raise RecordingError(f"{self.info.path}: no {', '.join(absent)} messages, no tick to read{cut}")
        dt = _metadata_dt(self.info.metadata)
        fields = {tp: b.decoder.columns(b.messages[:1], np.zeros(1, dtype=np.int64), dt).keys()
                  for tp, b in buffers.items()}
        sources = _sources(self.info.path, self.required, self.optional, fields.get)
        self.names = list(sources)
        for tp in set(buffers) - {tp for tp, _ in sources.values()}:
            del buffers[tp]
        return sources

    def _give(self, buffers: dict[str, _Buffer], final: bool) -> Iterator[dict[str, np.ndarray]]:
        """Every whole chunk of ticks that every topic has passed (final: every tick left)."""
        if self._sources is None:
            self._sources = self._settle(buffers)
        for b in buffers.values():
            b.sort()
        # a tick up to the earliest of the topics' latest times is complete in every topic
        settled = min(b.log_time_ns[-1] for b in buffers.values()) if buffers and not final else None
        common = _common_ticks(b.log_time_ns if settled is None else b.log_time_ns[b.log_time_ns <= settled]
                               for b in buffers.values())
        dt = _metadata_dt(self.info.metadata)
        n = common.size if final else common.size - common.size % self.chunk_ticks
        for start in range(0, n, self.chunk_ticks):
            ticks = common[start:start + self.chunk_ticks]
            topics = {tp: b.take_until(ticks[-1], dt) for tp, b in buffers.items()}
            self._given_until = int(ticks[-1])
            yield _pick(self._sources, topics, ticks)


class _Buffer:
    """One topic's messages not yet given out, in log-time order once sorted."""

    def __init__(self, decoder: ChannelDecoder) -> None:
        self.decoder = decoder
        self.messages: list[Message] = []
        self.log_time_ns = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.messages)

    def append(self, msg: Message) -> None:
        self.messages.append(msg)

    def sort(self) -> None:
        self.messages.sort(key=lambda m: m.log_time)
        self.log_time_ns = np.fromiter((m.log_time for m in self.messages), dtype=np.int64, count=len(self.messages))

    def take_until(self, log_time_ns: int, dt: float | None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Removes the (sorted) messages up to log_time_ns; returns their log times and columns."""
        k = int(np.searchsorted(self.log_time_ns, log_time_ns, side="right"))
        msgs, self.messages = self.messages[:k], self.messages[k:]
        times, self.log_time_ns = self.log_time_ns[:k], self.log_time_ns[k:]
        return times, self.decoder.columns(msgs, times, dt)


def series_for_metrics(rec: Recording) -> dict[str, np.ndarray]:
    """Exactly the per-tick arrays compute_metrics takes (python/nscbf/metrics.py), from the recording."""
    s = aligned_series(rec, METRICS_SERIES)
    out = {n: s[n] for n in METRICS_SERIES}
    # per-tick D_s of the part /truth reports at each link (recordings before people lack it)
    out.update({k: v for k, v in aligned_series(rec, ["safety_distance_t"], missing_ok=True).items() if k != "t"})
    return out


def _metric_parts(rec: Recording) -> list[str]:
    """The one name of /truth's per-link values: the episode's part, or, with several parts, a name
    saying that each link has its own closest part (the per-part metrics need the episode's series)."""
    parts = json.loads(rec.metadata.get("truth", {}).get("parts", '["operator/head"]'))
    return parts if len(parts) == 1 else ["closest part per link"]


def metrics_params(rec: Recording) -> dict[str, Any]:
    """compute_metrics' keyword arguments (a_br, safety_distance, q_mid, dt, tank_delta, qd_max, and q_min, q_max
    where the recording has them: those made before did not store the position limits), from the metadata
    record METRICS_RECORD that the runner writes."""
    md = rec.metadata.get(METRICS_RECORD, {})
    lacking = {"a_br", "safety_distance", "q_mid", "dt", "tank_delta", "qd_max"} - md.keys()
    if lacking:
        raise RecordingError(f"{rec.path}: metadata '{METRICS_RECORD}' lacks {', '.join(sorted(lacking))}")
    try:
        return {"a_br": float(md["a_br"]), "safety_distance": np.asarray(json.loads(md["safety_distance"]), float),
                "q_mid": np.asarray(json.loads(md["q_mid"]), float), "dt": float(md["dt"]),
                "tank_delta": float(md["tank_delta"]), "qd_max": np.asarray(json.loads(md["qd_max"]), float),
                "parts": _metric_parts(rec),
                **({"q_min": np.asarray(json.loads(md["q_min"]), float), "q_max": np.asarray(json.loads(md["q_max"]), float)}
                   if "q_min" in md and "q_max" in md else {})}
    except (ValueError, TypeError) as e:
        raise RecordingError(f"{rec.path}: metadata {METRICS_RECORD}: {e}") from None
