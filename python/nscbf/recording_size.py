"""How big a recording is: runs a scenario (default join_boxes, ns_qp) into a temporary folder and prints
the file's size, split into what every file carries once (the /models meshes, zstd-compressed as in the
chunks) and the rest per simulated minute, and per channel the message count and uncompressed bytes
(what the chunks hold before zstd). docs/recording.md quotes its output.

    python -m nscbf.recording_size [SCENARIO] [--variant V]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections import Counter
from pathlib import Path

import zstandard
from mcap.reader import make_reader

from nscbf import scenario as scn
from nscbf.runner import run_episode


#: The topic written once per file whatever the episode's length.
ONCE = "/models"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m nscbf.recording_size", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default="scenarios/join_boxes.toml")
    p.add_argument("--variant", default="ns_qp", choices=scn.VARIANTS)
    args = p.parse_args(argv)
    sc = scn.load(args.scenario)
    with tempfile.TemporaryDirectory() as tmp:
        res = run_episode(sc, args.variant, Path(tmp), progress=False)
        size = res.mcap_path.stat().st_size
        raw, count = Counter(), Counter()
        once = 0
        with open(res.mcap_path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
                raw[channel.topic] += len(message.data)
                count[channel.topic] += 1
                if channel.topic == ONCE:
                    once += len(zstandard.ZstdCompressor(level=3).compress(message.data))
    minutes = res.metrics["duration_s"] / 60
    rate = (size - once) / 1e6 / minutes
    print(f"{sc.name} ({args.variant}): {res.metrics['steps']} ticks = {res.metrics['duration_s']:g} s simulated, "
          f"file {size / 1e6:.2f} MB = {once / 1e6:.2f} MB once ({ONCE}, compressed) + {rate:.1f} MB per "
          f"simulated minute ({rate / 60:.3f} MB/s)")
    print(f"{'topic':<15} {'messages':>9} {'uncompressed MB/min':>20}")
    for topic in sorted(raw, key=lambda t: -raw[t]):
        print(f"{topic:<15} {count[topic]:>9} {raw[topic] / 1e6 / minutes:>20.1f}")
    print(f"{'all':<15} {sum(count.values()):>9} {sum(raw.values()) / 1e6 / minutes:>20.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
