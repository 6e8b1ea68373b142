"""ground mocap-relay: a bad --to is refused up front, a dying source stops the relay."""

from __future__ import annotations

import threading
import time

import pytest

from companion.core.frames import AxisMap
from companion.ground.cli import main
from companion.ground.mocap_relay import MocapRelay, parse_target


@pytest.mark.parametrize("text", ["127.0.0.1:99999", "127.0.0.1", ":14600", "127.0.0.1:0",
                                  "127.0.0.1:x", "127.0.0.1:"])  # fmt: skip
def test_a_bad_to_is_refused_before_anything_starts(capsys, text):
    started = time.monotonic()
    rc = main(["mocap-relay", "--backend", "mock", "--option",
               "rigid_bodies=cf1(1,2,3,1,0,0,0)", "--body", "cf1", "--to", text,
               "--duration", "5"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and f"--to {text!r}: expected HOST:PORT" in err, err
    assert time.monotonic() - started < 2.0  # refused, not run for --duration


def test_parse_target():
    assert parse_target("10.0.0.2:14600") == ("10.0.0.2", 14600)
    assert parse_target("[::1]:65535") == ("[::1]", 65535)


def test_the_relay_stops_when_its_source_dies():
    def frames():
        yield time.monotonic(), {"cf1": ((1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0))}
        raise RuntimeError("mocap server went away")

    relay = MocapRelay("cf1", ("127.0.0.1", 9), AxisMap.parse("zup"))
    stop = threading.Event()
    lines: list[str] = []
    started = time.monotonic()
    try:
        stats = relay.run(frames(), stop, lines.append, 0.1)
    finally:
        relay.close()
    assert time.monotonic() - started < 2.0 and stop.is_set()
    assert stats.source_error == "RuntimeError: mocap server went away"
    assert stats.frames == 1 and lines
