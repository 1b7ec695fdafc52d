"""`nscbf run --live`: a Foxglove WebSocket client (the `websockets` package) subscribes and receives /tf and
/safety while the episode is recorded, and the server listens on the loopback address only by default
(read from the kernel's socket table: no traffic is sent anywhere but 127.0.0.1)."""

import json
import struct
import subprocess
import sys
import time

from websockets.sync.client import connect

from test_readback import short_scenario

SUBPROTOCOL = "foxglove.sdk.v1"


def listening_addresses(port: int) -> set[str]:
    """Local addresses of the TCP sockets listening on `port` (/proc/net/tcp, tcp6)."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            address, hex_port = local.split(":")
            if int(hex_port, 16) == port and state == "0A":  # TCP_LISTEN
                found.add(address)
    return found


def test_live_serves_tf_and_safety_on_loopback_only(tmp_path) -> None:
    scenario = short_scenario(tmp_path, duration=3.0)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "nscbf", "run", str(scenario), "--out", str(out), "--quiet",
                             "--live", "--port", "0", "--speed", "0.5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert "nscbf: live: ws://127.0.0.1:" in line, line
        port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        assert listening_addresses(port) == {"0100007F"}, "listens on 127.0.0.1 and nothing else"
        wanted = {"/tf", "/safety"}
        received: dict[str, int] = {}
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            channels: dict[str, int] = {}
            subscribed: dict[int, str] = {}
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and set(received) != wanted:
                frame = ws.recv(timeout=10)
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        channels.update({c["topic"]: c["id"] for c in msg["channels"]})
                        subs = [{"id": len(subscribed) + i + 1, "channelId": channels[t]}
                                for i, t in enumerate(sorted(wanted & set(channels) - set(subscribed.values())))]
                        if subs:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                            subscribed.update({s["id"]: next(t for t, c in channels.items() if c == s["channelId"])
                                               for s in subs})
                elif frame[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                    sub, log_time = struct.unpack_from("<IQ", frame, 1)
                    received[subscribed[sub]] = received.get(subscribed[sub], 0) + 1
                    assert len(frame) > 13 and log_time < 3_000_000_000
        assert set(received) == wanted, (received, channels)
    finally:
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    metrics = json.loads((out / "join_boxes.metrics.json").read_text())
    assert (out / "join_boxes.mcap").exists() and metrics["steps"] == 3000
    assert metrics["wall_s"] >= 3.0 / 0.5 - 0.05, "paced to real time x speed (3 s simulated at 0.5x)"
