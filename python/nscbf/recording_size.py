"""How big a recording is, and where its bytes go: runs a scenario (default join_boxes, ns_qp) into a
temporary folder (or reads an existing file with --file) and prints the file's size, split into what
every file carries once (the /models meshes, the schemas, metadata and attachments, the summary) and the
rest per simulated minute; then per channel the message count, the bytes before compression, the bytes
its messages take compressed on their own (zstd at the recorder's level, in the file's own chunks: an
attribution, since the chunks compress the channels together) and the bytes of its message indexes
(16 per message, outside the chunks, uncompressed: Foxglove's indexed reader needs them); then every
byte of the file, once: the per-time parts (those channel figures, the message record headers, what
compressing them together costs, the indexes, the chunk framing) and the once-per-file parts.
With --levels, also the trade-off of zstd's level: the file's chunks recompressed at several levels as
the writer compresses (streamed), with the CPU time per tick that costs (the zstd C library through
python-zstandard, one thread).
docs/recording.md quotes the output; --write-doc rewrites that quote in place.

    python -m nscbf.recording_size [SCENARIO] [--variant V] [--file MCAP] [--levels] [--write-doc docs/recording.md]
"""

from __future__ import annotations

import argparse
import io
import struct
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import zstandard
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Chunk, Message, MessageIndex
from mcap.stream_reader import StreamReader

from nscbf import scenario as scn
from nscbf.runner import run_episode

#: The topic written once per file whatever the episode's length.
ONCE = "/models"
#: The recorder's zstd level (the foxglove crate's default, 3).
ZSTD_LEVEL = 3
#: Bytes of a message index record before its entries (opcode, length, channel id, array length) and
#: per entry (log time, offset).
INDEX_HEADER, INDEX_ENTRY = 1 + 8 + 2 + 4, 16
#: The markers around the quoted output in docs/recording.md.
BEGIN, END = "<!-- recording_size output -->", "<!-- /recording_size output -->"


def _records(stream, *, inside_chunk: bool):
    """The records of a file (from its magic), or of a chunk's decompressed content; to the end of what is there."""
    records = StreamReader(stream, skip_magic=inside_chunk, emit_chunks=True, validate_crcs=False).records
    while True:
        try:
            yield next(records)
        except (StopIteration, EndOfFile):
            return


def breakdown(path: Path) -> tuple[Counter, Counter, Counter, Counter]:
    """Per topic: message count, bytes before compression, bytes compressed alone per chunk, index bytes."""
    count, raw, packed, index = Counter(), Counter(), Counter(), Counter()
    topics: dict[int, str] = {}
    compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    with open(path, "rb") as f:
        for rec in _records(f, inside_chunk=False):
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, MessageIndex):
                index[topics.get(rec.channel_id, rec.channel_id)] += INDEX_HEADER + INDEX_ENTRY * len(rec.records)
            elif isinstance(rec, Chunk):
                data = rec.data if rec.compression == "" else zstandard.ZstdDecompressor().decompress(
                    rec.data, max_output_size=rec.uncompressed_size)
                per_channel: dict[str, bytearray] = {}
                for inner in _records(io.BytesIO(data), inside_chunk=True):
                    if isinstance(inner, Channel):
                        topics[inner.id] = inner.topic
                    elif isinstance(inner, Message):
                        topic = topics.get(inner.channel_id, str(inner.channel_id))
                        count[topic] += 1
                        raw[topic] += len(inner.data)
                        per_channel.setdefault(topic, bytearray()).extend(inner.data)
                for topic, b in per_channel.items():
                    packed[topic] += len(compress_as_the_writer(compressor, bytes(b)))
    return count, raw, packed, index


#: The levels --levels tries.
LEVELS = (1, 2, 3, 4, 6, 9, 15, 19)


def compress_as_the_writer(compressor: zstandard.ZstdCompressor, data: bytes) -> bytes:
    """`data` compressed as the MCAP writer compresses a chunk: streamed, its size not known in advance,
    so zstd takes a level's parameters for inputs of unknown size (with the size given, it would take
    those for small inputs: at levels 15 and up, far stronger ones that the writer never gets)."""
    stream = compressor.compressobj(size=-1)
    return stream.compress(data) + stream.flush()


def chunk_contents(path: Path) -> list[bytes]:
    """Every chunk's content, decompressed, but the one holding the once-per-file /models (the --levels figures leave it out)."""
    out, topics = [], {}
    with open(path, "rb") as f:
        for rec in _records(f, inside_chunk=False):
            if isinstance(rec, Chunk):
                data = rec.data if rec.compression == "" else zstandard.ZstdDecompressor().decompress(
                    rec.data, max_output_size=rec.uncompressed_size)
                inner = list(_records(io.BytesIO(data), inside_chunk=True))
                topics.update({r.id: r.topic for r in inner if isinstance(r, Channel)})
                if not any(isinstance(r, Message) and topics.get(r.channel_id) == ONCE for r in inner):
                    out.append(data)
    return out


def levels_report(path: Path, ticks: int, duration_s: float) -> str:
    chunks = chunk_contents(path)
    lines = ["zstd level: chunk bytes (MB per simulated second, without /models) and CPU per tick (us),",
             "compressed as the writer does (streamed, size unknown)"]
    for level in LEVELS:
        compressor = zstandard.ZstdCompressor(level=level)
        t0 = time.process_time()
        size = sum(len(compress_as_the_writer(compressor, c)) for c in chunks)
        cpu = time.process_time() - t0
        lines.append(f"  level {level:2}: {size / 1e6 / duration_s:.3f} MB/s, {cpu / ticks * 1e6:6.1f} us per tick")
    return "\n".join(lines)


#: MCAP record opcodes (the spec's), as far as the accounting below names them.
OPCODES = {1: "header", 2: "footer", 3: "schema", 4: "channel", 5: "message", 6: "chunk", 7: "message index",
           8: "chunk index", 9: "attachment", 10: "attachment index", 11: "statistics", 12: "metadata",
           13: "metadata index", 14: "summary offset", 15: "data end"}
#: Bytes of a record's opcode and length, and of a message record's header (channel id, sequence, log and
#: publish time) before its data.
RECORD_PREFIX, MESSAGE_HEADER = 1 + 8, 2 + 4 + 8 + 8
#: Bytes of a chunk record before its compressed records, beside its compression name (the prefix, start
#: and end time, uncompressed size and CRC, the name's length, the records' length).
CHUNK_HEADER = RECORD_PREFIX + 8 + 8 + 8 + 4 + 4 + 8


def top_level_records(data: bytes):
    """(opcode, record bytes incl. prefix, body) of every top-level record after the magic."""
    off = 8
    while off + RECORD_PREFIX <= len(data):
        op, length = data[off], struct.unpack_from("<Q", data, off + 1)[0]
        yield op, data[off:off + RECORD_PREFIX + length], data[off + RECORD_PREFIX:off + RECORD_PREFIX + length]
        off += RECORD_PREFIX + length


def chunk_records(body: bytes) -> tuple[int, list[tuple[int, bytes]]]:
    """A chunk record's header bytes and its decompressed records as (opcode, record bytes)."""
    usize = struct.unpack_from("<Q", body, 16)[0]
    name_len = struct.unpack_from("<I", body, 28)[0]
    compression = body[32:32 + name_len].decode()
    data_len = struct.unpack_from("<Q", body, 32 + name_len)[0]
    data = body[40 + name_len:40 + name_len + data_len]
    if compression:
        data = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
    return CHUNK_HEADER + name_len, [(op, rec) for op, rec, _ in top_level_records(b"\0" * 8 + data)]


def accounting(path: Path) -> tuple[Counter, Counter]:
    """Every byte of the file, once: (once per file, per episode time), each a Counter of parts that sums
    to the file's size. Once: the magic, header, footer, metadata, attachments and their indexes,
    the summary's schema and channel records, statistics, summary offsets, data end, the schema and
    channel records inside the chunks (a channel's first use; compressed alone), /models (compressed
    alone, with its message index) and the framing, index and mixing of the chunk that holds it. Per
    episode time: the other chunks' framing, their compressed content split into the channels'
    messages compressed alone per chunk (as `breakdown`), the message record headers (channel id,
    sequence, log and publish time; compressed alone) and what compressing all of it together gains or
    loses against the parts ("mixing", negative when the chunk compresses better than its parts); and
    the message and chunk indexes."""
    once, per_time = Counter(), Counter()
    compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
    data = path.read_bytes()
    once["magic"] += 2 * 8
    topics: dict[int, str] = {}
    models_channel = None
    once_chunk_offsets: set[int] = set()
    offset = 8
    for op, record, body in top_level_records(data):
        name = OPCODES.get(op, f"opcode {op}")
        if op == 6:
            header, inner = chunk_records(body)
            for iop, rec in inner:
                if iop == 4:
                    cid, tlen = struct.unpack_from("<H", rec, RECORD_PREFIX)[0], struct.unpack_from("<I", rec, RECORD_PREFIX + 4)[0]
                    topics[cid] = rec[RECORD_PREFIX + 8:RECORD_PREFIX + 8 + tlen].decode()
                    if topics[cid] == ONCE:
                        models_channel = cid
            channels = {struct.unpack_from("<H", rec, RECORD_PREFIX)[0] for iop, rec in inner if iop == 5}
            # The chunk holding /models: its framing and mixing count once, its other messages per time.
            carrier = once if models_channel in channels else per_time
            if carrier is once:
                once_chunk_offsets.add(offset)
            carrier["chunk framing"] += header
            messages: dict[str, bytearray] = {}
            headers, definitions = bytearray(), bytearray()
            for iop, rec in inner:
                if iop == 5:
                    cid = struct.unpack_from("<H", rec, RECORD_PREFIX)[0]
                    messages.setdefault(topics.get(cid, str(cid)), bytearray()).extend(
                        rec[RECORD_PREFIX + MESSAGE_HEADER:])
                    headers.extend(rec[:RECORD_PREFIX + MESSAGE_HEADER])
                else:
                    definitions.extend(rec)
            parts = {f"{t} messages": len(compress_as_the_writer(compressor, bytes(b))) for t, b in messages.items()}
            parts["message record headers"] = len(compress_as_the_writer(compressor, bytes(headers)))
            if definitions:
                parts["schema and channel records in chunks"] = len(compress_as_the_writer(compressor, bytes(definitions)))
            for k, v in parts.items():
                (once if k in (f"{ONCE} messages", "schema and channel records in chunks") else per_time)[k] += v
            carrier["mixing"] += len(record) - header - sum(parts.values())
        elif op == 7:
            cid = struct.unpack_from("<H", body, 0)[0]
            (once if cid == models_channel else per_time)["message indexes"] += len(record)
        elif op == 8:
            chunk_offset = struct.unpack_from("<Q", body, 16)[0]
            (once if chunk_offset in once_chunk_offsets else per_time)["chunk indexes"] += len(record)
        else:
            once[f"{name} records" if op in (3, 4) else name] += len(record)
        offset += len(record)
    return once, per_time


def report(path: Path, name: str, ticks: int, duration_s: float) -> str:
    size = path.stat().st_size
    count, raw, packed, index = breakdown(path)
    once, per_time = accounting(path)
    minutes = duration_s / 60
    rate = sum(per_time.values()) / 1e6 / minutes
    lines = [f"{name}: {ticks} ticks = {duration_s:g} s simulated, file {size / 1e6:.2f} MB = "
             f"{sum(once.values()) / 1e6:.2f} MB once per file + {rate:.2f} MB per simulated minute "
             f"({rate / 60:.3f} MB/s)",
             "MB per simulated minute (the once-per-file /models counted over this episode):",
             f"{'topic':<15} {'messages':>9} {'uncompressed':>13} {'compressed':>11} {'index':>7}"]
    for topic in sorted(count, key=lambda t: -packed[t]):
        lines.append(f"{topic:<15} {count[topic]:>9} {raw[topic] / 1e6 / minutes:>13.2f} "
                     f"{packed[topic] / 1e6 / minutes:>11.2f} {index[topic] / 1e6 / minutes:>7.2f}")
    lines.append(f"{'all':<15} {sum(count.values()):>9} {sum(raw.values()) / 1e6 / minutes:>13.2f} "
                 f"{sum(packed.values()) / 1e6 / minutes:>11.2f} {sum(index.values()) / 1e6 / minutes:>7.2f}")
    lines.append("every byte of the file: per simulated minute (MB; sums to the rate above)")
    lines += [f"  {k:<40} {v / 1e6 / minutes:7.3f}" for k, v in sorted(per_time.items(), key=lambda kv: -kv[1])]
    lines.append("once per file (MB; with the above over the episode, sums to the file)")
    lines += [f"  {k:<40} {v / 1e6:7.3f}" for k, v in sorted(once.items(), key=lambda kv: -kv[1]) if v >= 500]
    small = sum(v for v in once.values() if v < 500)
    rest = f"the rest ({sum(v < 500 for v in once.values())} parts, each < 500 bytes)"
    lines.append(f"  {rest:<40} {small / 1e6:7.3f}" if small else "")
    return "\n".join(line for line in lines if line)


def write_doc(doc: Path, text: str) -> None:
    """Replaces the fenced block between the markers in `doc` with `text`."""
    content = doc.read_text()
    try:
        head, rest = content.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
    except ValueError:
        raise SystemExit(f"{doc}: lacks the markers {BEGIN} ... {END}") from None
    doc.write_text(f"{head}{BEGIN}\n```\n{text}\n```\n{END}{tail}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nscbf.recording_size", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default="scenarios/join_boxes.toml")
    p.add_argument("--variant", default="ns_qp", choices=scn.VARIANTS)
    p.add_argument("--file", type=Path, help="measure this recording instead of running the scenario")
    p.add_argument("--levels", action="store_true", help="also recompress the chunks at several zstd levels")
    p.add_argument("--write-doc", type=Path, metavar="MD", help="also rewrite the quoted output in MD")
    args = p.parse_args(argv)

    def measure(path: Path, name: str, ticks: int, duration_s: float) -> str:
        text = report(path, name, ticks, duration_s)
        return text + "\n" + levels_report(path, ticks, duration_s) if args.levels else text

    if args.file is not None:
        from nscbf.recording import read_recording
        rec = read_recording(args.file)
        t = rec["/joint_states"].time
        dt = float(t[1] - t[0]) if t.size > 1 else 0.0
        text = measure(args.file, args.file.name, t.size, t.size * dt)
    else:
        sc = scn.load(args.scenario)
        with tempfile.TemporaryDirectory() as tmp:
            res = run_episode(sc, args.variant, Path(tmp), progress=False, keep_series=False)
            text = measure(res.mcap_path, f"{sc.name} ({args.variant})", res.metrics["steps"],
                           res.metrics["duration_s"])
    print(text)
    if args.write_doc is not None:
        write_doc(args.write_doc, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
