"""`nscbf recover IN [-o OUT]`: rebuild a killed run's recording (no summary, no footer, cut inside its
last chunk) as a complete, indexed MCAP with everything that survived: schemas, channels, every whole
message, the metadata records and the attachments. The result is what `nscbf report` and any indexed
reader take. Default OUT: IN without its `.partial` suffix (`x.mcap.partial` -> `x.mcap`), else
`<stem>.recovered.mcap` beside IN. Exit 0 when something was kept, 2 when IN is no MCAP file.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from nscbf.errors import NscbfError
from nscbf.recording import PARTIAL_SUFFIX, RecordingError, Scan

EXIT_OK, EXIT_BAD_INPUT = 0, 2
#: Chunk size of the rebuilt file (uncompressed bytes), as the recorder writes it.
CHUNK_SIZE = 128 * 1024


class RecoverError(NscbfError, ValueError):
    """An input that holds no MCAP data, or an output that cannot be written."""


@dataclass(frozen=True)
class Recovered:
    """What `recover` kept."""

    out: Path
    messages: int
    topics: int
    metadata: int
    attachments: int
    last_log_time_ns: int | None
    complete: bool  # the input had its footer (nothing was lost)
    problem: str | None  # why the scan of the input stopped early


def default_output(path: Path) -> Path:
    if path.name.endswith(PARTIAL_SUFFIX):
        return path.with_name(path.name[: -len(PARTIAL_SUFFIX)])
    return path.with_name(f"{path.stem}.recovered.mcap")


def recover(src: str | Path, out: str | Path | None = None) -> Recovered:
    """Copies every record of `src` that can be read, in order, into a new indexed MCAP file (written to
    a temporary file beside `out`, then renamed)."""
    src = Path(src)
    dst = Path(out) if out is not None else default_output(src)
    if dst.resolve() == src.resolve():
        raise RecoverError(f"{dst}: the output would overwrite the input")
    try:
        f = open(src, "rb")
    except OSError as e:
        raise RecoverError(f"{src}: cannot open: {e.strerror or e}") from None
    fd, tmp = tempfile.mkstemp(prefix=f".{dst.name}.", suffix=".tmp", dir=dst.parent if dst.parent.exists() else None)
    try:
        with f, os.fdopen(fd, "wb") as g:
            result = _copy(src, f, g, dst)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return result


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _copy(src: Path, f: Any, g: Any, dst: Path) -> Recovered:
    writer = Writer(g, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
    started = False
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    counts = {"messages": 0, "metadata": 0, "attachments": 0}
    topics: set[str] = set()
    last: int | None = None
    complete = False
    scan = Scan(src)
    for record in scan.records(f):
        if not started:
            writer.start(profile="nscbf", library="nscbf recover")
            started = True
        if isinstance(record, Schema):
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            channel_ids[record.id] = writer.register_channel(
                record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), dict(record.metadata))
            topics.add(record.topic)
        elif isinstance(record, Message) and record.channel_id in channel_ids:
            writer.add_message(channel_ids[record.channel_id], record.log_time, record.data, record.publish_time,
                               record.sequence)
            counts["messages"] += 1
            last = record.log_time if last is None else max(last, record.log_time)
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
            counts["metadata"] += 1
        elif isinstance(record, Attachment):
            writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
            counts["attachments"] += 1
        elif isinstance(record, Footer):
            complete = True
    if not started:
        raise RecoverError(f"{src}: not an MCAP file (empty or shorter than its magic)")
    writer.finish()
    return Recovered(dst, counts["messages"], len(topics), counts["metadata"], counts["attachments"], last,
                     complete, scan.problem)


def add_recover_parser(sub: Any) -> None:
    p = sub.add_parser("recover", help="rebuild a killed run's recording as a complete MCAP file",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="IN", help="the recording to rebuild, e.g. recordings/join_boxes.mcap.partial")
    p.add_argument("-o", "--out", metavar="OUT", help="output file (default: IN without .partial, or "
                   "<stem>.recovered.mcap)")
    p.set_defaults(func=_cmd_recover)


def _cmd_recover(args: argparse.Namespace) -> int:
    try:
        r = recover(args.input, args.out)
    except (RecoverError, RecordingError) as e:
        print(f"nscbf: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    end = "-" if r.last_log_time_ns is None else f"{r.last_log_time_ns / 1e9:.3f} s"
    state = "the input was complete" if r.complete else f"the rest was lost: {r.problem or 'no footer'}"
    print(f"recovered {r.messages} messages on {r.topics} topics (up to t = {end}), {r.metadata} metadata "
          f"records and {r.attachments} attachments into {r.out}; {state}")
    return EXIT_OK
