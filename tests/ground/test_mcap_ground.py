"""MCAP on the ground: ``ground record X.mcap``, ``ground convert``, ``ground report`` of MCAP,
and ``ground live`` (a Foxglove WebSocket server) read by a client speaking the protocol.

Network on 127.0.0.1 only; every process is stopped in a ``finally`` or fixture."""

from __future__ import annotations

import json
import signal
import struct
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from companion.ground.convert import convert
from companion.ground.live import parse_listen
from companion.ground.mcap_files import McapRecorder
from companion.ground.recording import file_kind, load_flights
from companion.ground.report import build_report
from companion.logs.log_files import tlog_frame
from companion.logs.mcap_log import read_mcap
from companion.logs.state_log import read_state_log
from companion.mavlink.env import mavlink
from companion.service.config import TelemetryConfig
from companion.telemetry.publisher import ZenohTelemetry
from lab.harness import free_tcp_port as free_port
from tests.ground.test_ground import fly_and_publish, ground_cli, procs, wait_peer
from tests.telemetry.test_telemetry import hovering_core, run_loop

REPO = Path(__file__).resolve().parents[2]
__all__ = ["procs"]  # the fixture, imported for these tests


def record_two_formats(tmp_path: Path, procs, cycles: int, kill: bool = False):
    """``ground record`` to .mcap and to .jsonl at once while ``cycles`` cycles are published."""
    port = free_port()
    tm = ZenohTelemetry(TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    paths = tmp_path / "rec.mcap", tmp_path / "rec.jsonl"
    try:
        recs = []
        for p in paths:
            rec = ground_cli("record", str(p), "--connect", f"tcp/127.0.0.1:{port}",
                             "--flush", "0.05")  # fmt: skip
            procs.append(rec)
            recs.append(rec)
            assert "ground record" in rec.stderr.readline()
        assert wait_peer(tm.session, 5.0)
        time.sleep(1.0)  # the recorders' subscriptions reach the vehicle
        run_loop(tm, hovering_core(), cycles)
        time.sleep(0.5)
        for rec in recs:
            rec.send_signal(signal.SIGKILL if kill else signal.SIGINT)
            _, err = rec.communicate(timeout=10)
            assert kill or rec.returncode == 0, err
    finally:
        tm.close()
    return paths


def test_record_mcap_has_typed_channels_and_every_cycle(tmp_path, procs):
    n = 150
    mcap_path, jsonl_path = record_two_formats(tmp_path, procs, n)
    with mcap_path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        counts = summary.statistics.channel_message_counts
        by_topic = {c.topic: counts[cid] for cid, c in summary.channels.items()}
        schema = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        times = [m.log_time for _, _, m in reader.iter_messages(topics=["/vehicle1/state"])]
    assert abs(by_topic["/vehicle1/state"] - n) <= 0.01 * n
    assert by_topic["/vehicle1/tf"] == by_topic["/vehicle1/setpoint"] == by_topic["/vehicle1/state"]
    assert schema["/vehicle1/state"] == "adaptive_flight.State"
    assert schema["/vehicle1/tf"] == "foxglove.FrameTransform"
    assert schema["/vehicle1/setpoint"] == "foxglove.PoseInFrame"
    assert {"/vehicle1/command_u", "/vehicle1/a_hat", "/vehicle1/mode"} <= set(by_topic)
    assert times == sorted(times)
    assert file_kind(mcap_path) == "mcap-recording"
    # the same cycles as the JSON Lines recording of the same flight
    a, b = load_flights(mcap_path)["vehicle1"], load_flights(jsonl_path)["vehicle1"]
    common = {r["seq"] for r in a} & {r["seq"] for r in b}
    assert len(common) >= 0.99 * n
    assert [r for r in a if r["seq"] in common] == [r for r in b if r["seq"] in common]
    # converted, the JSON recording gives the MCAP recording's records
    conv = tmp_path / "conv.mcap"
    assert convert(jsonl_path, conv)[0] == "recording -> mcap"
    assert load_flights(conv) == load_flights(jsonl_path)
    back = tmp_path / "back.jsonl"
    convert(mcap_path, back)
    assert load_flights(back) == load_flights(mcap_path)


def test_record_mcap_killed_hard_is_readable_up_to_its_last_chunk(tmp_path, procs):
    mcap_path, _ = record_two_formats(tmp_path, procs, 250, kill=True)
    contents = read_mcap(mcap_path)
    assert contents.truncated  # no summary: cut off, and the reader says so
    seqs = [m.msg["seq"] for m in contents.by_topic("/vehicle1/state")]
    assert len(seqs) >= 100 and seqs == sorted(seqs)
    assert len(load_flights(mcap_path)["vehicle1"]) >= 100


def test_a_payload_that_is_not_telemetry_is_kept_and_counted(tmp_path):
    p = tmp_path / "r.mcap"
    rec = McapRecorder(p, "adaptive/**")
    good = json.dumps({"v": 1, "vehicle": "v1", "seq": 1, "t": 0.5, "mode": "hold"}).encode()
    rec.write("adaptive/v1/state", good, 100.0)
    rec.write("adaptive/v1/state", b"\xff garbage", 100.1)
    rec.write("not-a-key", good, 100.2)
    rec.close()
    assert rec.samples == 3 and rec.bad == 2
    contents = read_mcap(p)
    assert len(contents.by_topic("/ground/unreadable")) == 2
    assert [m.msg["seq"] for m in contents.by_topic("/v1/state")] == [1]


def test_converted_state_log_gives_the_same_report(tmp_path):
    log_path = tmp_path / "flight.state.jsonl"

    class NoTelemetry:
        def publish_cycle(self, snap, wake=True) -> None:
            pass

    fly_and_publish(NoTelemetry(), log_path, duration=24.0, t_on=8.0)
    mcap_path = tmp_path / "flight.state.mcap"
    out = ground_cli("convert", str(log_path), str(mcap_path))
    _, err = out.communicate(timeout=60)
    assert out.returncode == 0 and "state log -> mcap" in err, err
    assert file_kind(mcap_path) == "mcap-state-log"
    from_log, from_mcap = build_report(log_path), build_report(mcap_path)
    assert from_mcap.table == from_log.table and from_mcap.summaries == from_log.summaries
    back = tmp_path / "back.jsonl"
    convert(mcap_path, back)
    a, b = read_state_log(back), read_state_log(log_path)
    assert a.records == b.records and a.events == b.events


def test_convert_refuses_what_it_cannot_do(tmp_path):
    p = tmp_path / "x.jsonl"
    p.write_text("not json\n")
    with pytest.raises(ValueError, match="neither a ground recording nor"):
        convert(p, tmp_path / "x.mcap")
    with pytest.raises(ValueError, match=r"\.mcap or \.jsonl"):
        convert(p, tmp_path / "x.csv")
    out = ground_cli("convert", str(p), str(tmp_path / "x.mcap"))
    _, err = out.communicate(timeout=60)
    assert out.returncode == 2 and "ground convert:" in err


def test_tlog_converts_with_statustext_as_log(tmp_path):
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = []
    for k in range(20):
        t = 1_700_000_000_000_000 + k * 20_000
        hb = mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav)
        att = mav.attitude_encode(k * 20, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(mav)
        frames += [tlog_frame(hb, t), tlog_frame(att, t + 1)]
    text = mav.statustext_encode(4, b"Preflight Fail: baro").pack(mav)
    frames.append(tlog_frame(text, 1_700_000_001_000_000))
    tlog = tmp_path / "f.tlog"
    tlog.write_bytes(b"".join(frames))
    out = tmp_path / "f.mcap"
    assert convert(tlog, out)[0] == "tlog -> mcap"
    contents = read_mcap(out)
    assert len(contents.by_topic("/mavlink/ATTITUDE")) == 20
    assert contents.by_topic("/mavlink/ATTITUDE")[3].msg["roll"] == pytest.approx(0.1)
    (log,) = contents.by_topic("/mavlink/log")
    assert log.msg["level"] == 3 and "baro" in log.msg["message"]
    assert contents.channels["/mavlink/log"] == "foxglove.Log"


# -- ground live -----------------------------------------------------------------------------------
def test_listen_address_is_checked():
    assert parse_listen("127.0.0.1:8765") == ("127.0.0.1", 8765)
    for bad in ("8765", "host:", "host:port", "h:70000"):
        with pytest.raises(ValueError, match="HOST:PORT"):
            parse_listen(bad)


class FoxgloveClient:
    """A minimal client of the Foxglove WebSocket protocol (subprotocol ``foxglove.sdk.v1``,
    the one Foxglove's SDK server speaks): collects advertised channels, subscribes to topics,
    decodes message-data frames (opcode 1, subscription id u32, log time u64, payload)."""

    def __init__(self, url: str) -> None:
        from websockets.sync.client import connect

        self._connect = connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=10)
        self.ws = self._connect.__enter__()
        self.channels: dict[str, dict] = {}
        self.subs: dict[int, str] = {}
        self.received: dict[str, list[tuple[float, dict]]] = {}
        self.server_info: dict = {}

    def pump(self, duration: float, want: tuple[str, ...] = (), stop=None) -> None:
        """Receive for ``duration`` s (or until ``stop`` is set), subscribing to ``want``."""
        deadline = time.monotonic() + duration
        while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            try:
                frame = self.ws.recv(timeout=min(max(deadline - time.monotonic(), 0.01), 0.2))
            except TimeoutError:
                continue
            if isinstance(frame, str):
                self.on_json(json.loads(frame), want)
            elif frame[0] == 1:
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                topic = self.subs[sub_id]
                self.received.setdefault(topic, []).append((time.time(), json.loads(frame[13:])))

    def on_json(self, msg: dict, want: tuple[str, ...]) -> None:
        if msg.get("op") == "serverInfo":
            self.server_info = msg
        elif msg.get("op") == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch
                if ch["topic"] in want:
                    sub_id = len(self.subs) + 1
                    self.subs[sub_id] = ch["topic"]
                    sub = {"id": sub_id, "channelId": ch["id"]}
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))

    def close(self) -> None:
        self._connect.__exit__(None, None, None)


def test_ground_live_serves_the_telemetry_to_a_foxglove_client(procs):
    zport, wport = free_port(), free_port()
    tm = ZenohTelemetry(TelemetryConfig(listen=(f"tcp/127.0.0.1:{zport}",)))
    client = None
    stop = threading.Event()
    try:
        live = ground_cli("live", "--connect", f"tcp/127.0.0.1:{zport}",
                          "--address", f"127.0.0.1:{wport}")  # fmt: skip
        procs.append(live)
        assert f"ws://127.0.0.1:{wport}" in live.stderr.readline()
        assert wait_peer(tm.session, 5.0)
        client = FoxgloveClient(f"ws://127.0.0.1:{wport}")
        core = hovering_core()
        run_loop(tm, core, 25)  # the channels are advertised once data flows
        client.pump(3.0, want=("/vehicle1/state", "/vehicle1/tf"))
        assert "/vehicle1/state" in client.subs.values()
        assert client.channels["/vehicle1/state"]["schemaName"] == "adaptive_flight.State"
        assert client.channels["/vehicle1/tf"]["schemaName"] == "foxglove.FrameTransform"
        assert client.channels["/vehicle1/state"]["encoding"] == "json"
        assert "clientPublish" not in client.server_info.get("capabilities", [])  # read-only
        client.received.clear()
        n = 250  # 5 s at 50 Hz, received while they are published
        pumped = threading.Event()
        pumper = threading.Thread(target=client.pump, args=(60.0, (), pumped), daemon=True)

        def publish() -> None:
            run_loop(tm, core, n)
            stop.set()

        pub = threading.Thread(target=publish, daemon=True)
        pumper.start()
        pub.start()
        pub.join(timeout=60.0)
        assert stop.is_set()
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and len(client.received.get("/vehicle1/state", [])) < n:
            time.sleep(0.1)
        pumped.set()
        pumper.join(timeout=5.0)
        seqs = [m["seq"] for _, m in client.received.get("/vehicle1/state", [])]
        window = set(range(26, 26 + n))
        assert len(window & set(seqs)) >= 0.95 * n
        assert seqs == sorted(seqs)
        tfs = [m for _, m in client.received.get("/vehicle1/tf", [])]
        assert tfs and tfs[-1]["parent_frame_id"] == "world"
    finally:
        if client is not None:
            client.close()
        tm.close()
    live.send_signal(signal.SIGINT)
    _, err = live.communicate(timeout=10)
    assert live.returncode == 0, err
    assert "0 unreadable" in err


def test_the_layout_names_only_channels_that_exist():
    from companion.logs.mcap_log import DERIVED_TOPICS, TOPIC_SCHEMAS

    layout = json.loads((REPO / "docs" / "foxglove-layout.json").read_text())
    text = json.dumps(layout)
    import re

    topics = set(re.findall(r"/vehicle1/([a-z_]+)", text))
    assert topics and topics <= set(TOPIC_SCHEMAS) | set(DERIVED_TOPICS)
    fields = set(re.findall(r"/vehicle1/state\.([a-z_]+)", text))
    assert fields <= set(TOPIC_SCHEMAS["state"]["properties"])
    for topic in ("command_u", "a_hat"):
        used = set(re.findall(rf"/vehicle1/{topic}\.([a-z_0-9]+)", text))
        assert used <= set(TOPIC_SCHEMAS[topic]["properties"])


@pytest.mark.slow
def test_ground_live_while_the_sitl_stack_flies(tmp_path, procs):
    """sitl serve + companion run (realtime, 50 Hz) + ground live: a Foxglove client decodes
    >= 95 % of the state cycles of a 10 s window."""
    from tests.e2e_helpers import start_flight
    from tests.ground.test_ground import telemetry_table

    zport, wport = free_port(), free_port()
    f = start_flight(
        tmp_path,
        lockstep=False,
        sequence={"land_after": 25.0, "exit_when_landed": True},
        companion_tables=telemetry_table(zport, "uav1"),
    )
    client = None
    try:
        live = ground_cli("live", "--connect", f"tcp/127.0.0.1:{zport}",
                          "--address", f"127.0.0.1:{wport}")  # fmt: skip
        procs.append(live)
        assert f"ws://127.0.0.1:{wport}" in live.stderr.readline()
        client = FoxgloveClient(f"ws://127.0.0.1:{wport}")
        deadline = time.monotonic() + 20.0
        while "/uav1/state" not in client.subs.values() and time.monotonic() < deadline:
            client.pump(0.5, want=("/uav1/state",))
        assert "/uav1/state" in client.subs.values(), sorted(client.channels)
        client.pump(12.0)
    finally:
        if client is not None:
            client.close()
        f.stop()
    seqs = sorted({m["seq"] for _, m in client.received.get("/uav1/state", [])})
    assert seqs, "no state message decoded"
    start = seqs[0] + 25  # past the subscription's first half-second
    window = set(range(start, start + 500))  # 10 s at 50 Hz (decimation 1)
    assert len(window & set(seqs)) >= 0.95 * len(window)


def test_ground_live_accepts_the_sdk_subprotocol_and_refuses_the_older_one():
    """What docs/logging.md says about clients: ``foxglove.sdk.v1`` is served, a client that
    offers only ``foxglove.websocket.v1`` (older Lichtblick releases) gets HTTP 400."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from companion.ground.live import start_live_server

    server, bridge = start_live_server("127.0.0.1:0")
    url = f"ws://127.0.0.1:{server.port}"
    try:
        with pytest.raises(InvalidStatus) as refused:
            connect(url, subprotocols=["foxglove.websocket.v1"], open_timeout=5)
        assert refused.value.response.status_code == 400
        both = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
        with connect(url, subprotocols=both, open_timeout=5) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
    finally:
        bridge.close()
        server.stop()
