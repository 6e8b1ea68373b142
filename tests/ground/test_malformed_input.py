"""Foreign and malformed telemetry: decoded or refused once, never the end of a ground tool."""

from __future__ import annotations

import json
import re
import signal
import time

import pytest
from mcap.reader import make_reader

from companion.ground.cli import SampleGuard
from companion.ground.live import LiveBridge
from companion.ground.mcap_files import McapRecorder
from companion.ground.recording import Recorder, cycle_records, read_recording
from companion.ground.view import FleetView, render
from companion.logs.mcap_log import McapFile, read_mcap
from companion.telemetry.messages import SchemaError, decode
from lab.harness import free_tcp_port
from tests.ground.test_ground import ground_cli, procs, wait_peer

__all__ = ["procs"]  # the fixture, imported for these tests


def _nested(depth: int) -> str:
    return "[" * depth + "]" * depth


ENVELOPE = '{"v":1,"vehicle":"evil","seq":7'
HOSTILE = {
    "lone surrogate": ENVELOPE + ',"t":1.0,"kind":"x","detail":"\\ud800"}',
    "surrogate key": ENVELOPE + ',"t":1.0,"\\udc00":1}',
    "integer beyond 64 bits": ENVELOPE + ',"t":1.0,"x":1180591620717411303424}',
    "400 nested arrays": ENVELOPE + ',"t":1.0,"x":' + _nested(400) + "}",
    "100000 nested arrays": ENVELOPE + ',"t":1.0,"x":' + _nested(100_000) + "}",
    "t beyond uint64 ns": ENVELOPE + ',"t":1e12,"position":[0,0,0],"beta":[0,0,0,0]}',
    "t 1e300": ENVELOPE + ',"t":1e300}',
    "t of 400 digits": ENVELOPE + ',"t":' + "9" * 400 + "}",
    "negative t": ENVELOPE + ',"t":-1.0}',
    "t a string": ENVELOPE + ',"t":"now"}',
    "beta a number": ENVELOPE + ',"t":1.0,"beta":5}',
    "beta an object": ENVELOPE + ',"t":1.0,"beta":{"a":1}}',
    "e of 3": ENVELOPE + ',"t":1.0,"e":[0,0,0]}',
    "e of strings": ENVELOPE + ',"t":1.0,"e":["a","b","c","d"]}',
    "v_prime a string": ENVELOPE + ',"t":1.0,"v_prime":"x"}',
    "detail a number": ENVELOPE + ',"t":1.0,"kind":"mode","detail":5}',
    "seq negative": '{"v":1,"vehicle":"evil","seq":-1,"t":1.0}',
    "seq a bool": '{"v":1,"vehicle":"evil","seq":true,"t":1.0}',
    "vehicle a list": '{"v":1,"vehicle":[1],"seq":1,"t":1.0}',
}
GOOD = {
    "v": 1,
    "vehicle": "v1",
    "seq": 1,
    "t": 0.5,
    "mode": "hold",
    "stream": True,
    "beta": [0.8, 0.0, 0.01, None],
    "position": [0.0, 0.0, 0.8],
    "a_hat": [[1.0, 2.0], [3.0, 4.0]],
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_decode_refuses_what_the_tools_cannot_write_back_or_use(name):
    with pytest.raises(SchemaError):
        decode(HOSTILE[name].encode())


def test_decode_accepts_a_message_of_the_schema():
    assert decode(json.dumps(GOOD).encode()) == GOOD


def _good(seq: int) -> bytes:
    return json.dumps({**GOOD, "seq": seq, "t": 0.02 * seq}).encode()


def test_jsonl_recorder_keeps_going_after_every_hostile_payload(tmp_path):
    path = tmp_path / "h.jsonl"
    rec = Recorder(path, "adaptive/**")
    rec.write("adaptive/v1/state", _good(1), 100.0)
    for payload in HOSTILE.values():
        rec.write("adaptive/evil/state", payload.encode(), 100.1)
    rec.write("adaptive/v1/state", _good(2), 100.2)
    rec.close()
    got = read_recording(path)
    assert rec.bad == got.bad_payloads == len(HOSTILE) and got.bad_lines == 0
    assert [r["seq"] for r in cycle_records(got)["v1"]] == [1, 2]


def test_mcap_recorder_keeps_going_and_its_file_stays_whole(tmp_path):
    path = tmp_path / "h.mcap"
    rec = McapRecorder(path, "adaptive/**")
    rec.write("adaptive/v1/state", _good(1), 100.0)
    for payload in HOSTILE.values():
        rec.write("adaptive/evil/state", payload.encode(), 100.1)
    rec.write("adaptive/v1/state", _good(2), 100.2)
    rec.close()
    assert rec.bad == len(HOSTILE)
    with path.open("rb") as fh:  # the mcap library reads every message
        topics = [c.topic for _, c, _ in make_reader(fh).iter_messages()]
    assert topics.count("/v1/state") == 2 and topics.count("/ground/unreadable") == len(HOSTILE)
    contents = read_mcap(path)
    assert contents.truncated == "" and contents.bad_messages == 0


def test_an_mcap_time_out_of_range_is_refused_before_the_writer_sees_it(tmp_path):
    path = tmp_path / "t.mcap"
    with path.open("wb") as fh:
        f = McapFile(fh, {"schema": "x"})
        f.write("/a", "s", {"k": 1}, 1_000)
        for log_ns, pub_ns in ((2**64, None), (-1, None), (1_000, 10**21), (1_000, 1.5)):
            with pytest.raises(ValueError, match="uint64"):
                f.write("/a", "s", {"k": 2}, log_ns, pub_ns)
        f.write("/a", "s", {"k": 3}, 2_000)
        f.finish()
    assert f.messages == 2
    with path.open("rb") as fh:
        assert [json.loads(m.data)["k"] for _, _, m in make_reader(fh).iter_messages()] == [1, 3]


def test_mcap_recorder_flush_makes_every_flushed_sample_readable(tmp_path):
    """What a SIGKILL leaves: the file as written so far, read while the recorder is open."""
    path = tmp_path / "k.mcap"
    rec = McapRecorder(path, "adaptive/**", flush_s=0.05)
    for seq in range(1, 6):
        rec.write("adaptive/v1/state", _good(seq), 100.0 + seq)
        time.sleep(0.06)
        rec.maybe_flush()
    contents = read_mcap(path)
    assert contents.truncated  # no summary yet
    assert [m.msg["seq"] for m in contents.by_topic("/v1/state")] == [1, 2, 3, 4, 5]
    rec.close()


def test_live_bridge_counts_hostile_payloads_and_goes_on():
    import foxglove

    bridge = LiveBridge(foxglove.Context())
    try:
        bridge.publish("adaptive/v1/state", _good(1), 100.0)
        for payload in HOSTILE.values():
            bridge.publish("adaptive/evil/events", payload.encode(), 100.1)
        bridge.publish("adaptive/v1/state", _good(2), 100.2)
    finally:
        bridge.close()
    assert bridge.bad == len(HOSTILE)
    assert bridge.messages == 2  # the two states (no tf: beta holds a null)


def test_the_view_shows_a_dash_for_a_malformed_field_and_escapes_text():
    fleet = FleetView()
    fleet.apply("evil", "state", {"t": 10**400, "beta": 5, "e": [1, "a"], "v_prime": "x"}, 1.0)
    fleet.apply("evil", "a_hat", {"rel_dev": {"a": 1}}, 1.0)
    fleet.apply("evil", "events", {"t": 10**400, "kind": "mode",
                                   "detail": "\x1b[2J\x1b[31mPWNED\x1b[0m\n"}, 1.0)  # fmt: skip
    fleet.apply("evil", "health", {"failsafe": "\x07", "link": {"d": "\x1b[2J"}}, 1.0)
    fleet.apply("x\x1b[2J", "mode", {"mode": "\x1b]0;title\x07"}, 1.0)
    text = render(fleet, 2.0)
    assert all(ch.isprintable() or ch == "\n" for ch in text), repr(text)
    assert "t - s" in text and "z - m" in text and "V' -" in text and "errors   -" in text
    assert "\\x1b[2J\\x1b[31mPWNED" in text and "event    - s mode" in text


def test_the_view_cuts_a_long_text():
    fleet = FleetView()
    fleet.apply("v1", "events", {"t": 1.0, "kind": "mode", "detail": "x" * 100_000}, 1.0)
    assert max(len(line) for line in render(fleet, 2.0).splitlines()) < 300


def test_sample_guard_counts_a_failing_sample_once_on_stderr_and_goes_on(capsys):
    got = []

    def sink(key: str, payload: bytes, rx: float) -> None:
        if payload == b"bad":
            raise TypeError("cannot encode")
        got.append(payload)

    guard = SampleGuard("record", sink)
    for payload in (b"a", b"bad", b"bad", b"b"):
        guard("adaptive/v1/state", payload, 1.0)
    assert got == [b"a", b"b"] and guard.failed == 2
    assert capsys.readouterr().err.count("could not be handled") == 1


def test_record_and_watch_survive_hostile_payloads_on_the_wire(tmp_path, procs):
    """The CLIs, end to end: a peer on 127.0.0.1 puts every hostile payload between good ones."""
    import zenoh

    port = free_tcp_port()
    conf = {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
            "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}  # fmt: skip
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    paths = tmp_path / "h.jsonl", tmp_path / "h.mcap"
    connect = ("--connect", f"tcp/127.0.0.1:{port}", "--duration", "30")
    try:
        tools = [ground_cli("record", str(p), *connect) for p in paths]
        tools.append(ground_cli("watch", "--plain", "--rate", "20", *connect))
        procs.extend(tools)
        for tool in tools[:2]:
            assert "ground record" in tool.stderr.readline()
        assert wait_peer(session, 10.0, count=len(tools))  # every tool connected
        time.sleep(3.0)  # and their subscriptions reach this peer
        block = {"congestion_control": zenoh.CongestionControl.BLOCK}  # Zenoh's put may drop
        session.put("adaptive/v1/state", _good(1), **block)
        for payload in HOSTILE.values():
            session.put("adaptive/evil/events", payload.encode(), **block)
            time.sleep(0.02)
        session.put("adaptive/v1/state", _good(2), **block)
        time.sleep(1.0)
        results = []
        for tool in tools:
            assert tool.poll() is None, tool.communicate(timeout=5)
            tool.send_signal(signal.SIGINT)
            results.append(tool.communicate(timeout=10))
    finally:
        session.close()
    assert [t.returncode for t in tools] == [0, 0, 0], results
    for _, err in results[:2]:
        assert f"{len(HOSTILE) + 2} samples ({len(HOSTILE)} unreadable)" in err, err
    assert [r["seq"] for r in cycle_records(read_recording(paths[0]))["v1"]] == [1, 2]
    assert [m.msg["seq"] for m in read_mcap(paths[1]).by_topic("/v1/state")] == [1, 2]
    out = results[2][0]
    # the view's own subscription may come up after the first payloads on a loaded host: it
    # must have counted what it got as unreadable, kept running and drawn no escape code
    counts = [int(m) for m in re.findall(r"(\d+) unreadable sample\(s\)", out)]
    assert "\x1b" not in out and counts and 1 <= max(counts) <= len(HOSTILE), out[-2000:]
