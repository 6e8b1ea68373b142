"""The mocap receiver: accepted positions in the controller frame, every rejection counted."""

from __future__ import annotations

import math
import os
import socket
import time

import pytest

from companion.mocap_receiver import MocapReceiver
from companion.service_config import MocapConfig
from tests.e2e_helpers import encoder, free_udp_port, pack, wait_for

MAV = encoder(255, 197)


def mocap(usec: int, x: float, y: float, z: float) -> bytes:
    return pack(MAV, MAV.att_pos_mocap_encode(usec, (1.0, 0.0, 0.0, 0.0), x, y, z))


def vision(usec: int, x: float, y: float, z: float) -> bytes:
    return pack(MAV, MAV.vision_position_estimate_encode(usec, x, y, z, 0.0, 0.0, 0.0))


@pytest.fixture
def rx():
    r = MocapReceiver(MocapConfig(listen=f"127.0.0.1:{free_udp_port()}", latency=0.01))
    try:
        yield r
    finally:
        r.close()


def test_ned_converted_and_time_is_arrival_minus_latency(rx):
    s = rx.accept(mocap(1000, 1.0, 2.0, -0.8), "127.0.0.1", 5.0)
    assert (s.x, s.y, s.z) == pytest.approx((1.0, -2.0, 0.8))
    assert s.t == pytest.approx(4.99)
    s = rx.accept(vision(2000, -1.0, 0.5, -0.3), "127.0.0.1", 5.1)
    assert (s.x, s.y, s.z) == pytest.approx((-1.0, -0.5, 0.3))
    assert rx.counters.accepted == 2


@pytest.mark.parametrize(
    ("data", "source", "reason"),
    [
        (mocap(10, 0, 0, 0), "10.0.0.9", "wrong_source"),
        (mocap(10, 0, 0, 0) + bytes(300), "127.0.0.1", "oversized"),
        (os.urandom(40), "127.0.0.1", "undecodable"),
        (mocap(10, 0, 0, 0)[:-3], "127.0.0.1", "undecodable"),
        (bytes([*mocap(10, 0, 0, 0)[:-1], 0]), "127.0.0.1", "undecodable"),
        (pack(MAV, MAV.heartbeat_encode(6, 8, 0, 0, 0)), "127.0.0.1", "wrong_type"),
        (mocap(10, math.nan, 0, 0), "127.0.0.1", "non_finite"),
        (vision(10, 0, math.inf, 0), "127.0.0.1", "non_finite"),
        (mocap(10, 0, 0, -1000.0), "127.0.0.1", "absurd"),
    ],
)
def test_each_rejection_reason_is_counted(rx, data, source, reason):
    assert rx.accept(data, source, 1.0) is None
    rejected = rx.counters.rejected()
    assert rejected[reason] == 1 and sum(rejected.values()) == 1
    assert rx.counters.accepted == 0


def test_out_of_order_rejected(rx):
    assert rx.accept(mocap(2000, 0, 0, 0), "127.0.0.1", 1.0) is not None
    assert rx.accept(mocap(2000, 0, 0, 0), "127.0.0.1", 1.1) is None
    assert rx.accept(mocap(1000, 0, 0, 0), "127.0.0.1", 1.2) is None
    assert rx.counters.out_of_order == 2


def test_sender_restart_is_followed_after_many_old_frames(rx):
    rx.accept(mocap(10**9, 0, 0, 0), "127.0.0.1", 1.0)
    results = [rx.accept(mocap(1000 + i, 0, 0, 0), "127.0.0.1", 1.0 + i) for i in range(60)]
    assert results[0] is None and results[-1] is not None


def test_socket_poll_only_from_allowed_sources(tmp_path):
    port = free_udp_port()
    rx = MocapReceiver(MocapConfig(listen=f"127.0.0.1:{port}", allowed_sources=("127.0.0.2",)))
    good = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    good.bind(("127.0.0.2", 0))
    bad = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        bad.sendto(mocap(1, 0, 0, -1.0), ("127.0.0.1", port))
        good.sendto(mocap(2, 0, 0, -1.0), ("127.0.0.1", port))
        got = []
        assert wait_for(lambda: bool(got.extend(rx.poll(3.0)) or got), 2.0)
        assert len(got) == 1 and got[0].z == pytest.approx(1.0)
        assert wait_for(lambda: rx.counters.wrong_source == 1 or rx.poll(3.0) and False, 1.0)
    finally:
        rx.close()
        good.close()
        bad.close()


def test_same_arrival_time_keeps_the_newest(rx):
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for i, z in enumerate((-0.1, -0.2, -0.3)):
            sender.sendto(mocap(100 + i, 0, 0, z), rx.address)
        got = []
        wait_for(lambda: bool(got.extend(rx.poll(7.0)) or rx.counters.accepted == 3), 2.0)
        assert got[-1].z == pytest.approx(0.3)
        assert len(got) + rx.counters.superseded == 3
    finally:
        sender.close()


def test_kernel_stamps_give_each_datagram_its_arrival_time():
    """Read late (the realtime service drains once per cycle), each datagram keeps the time it
    arrived: the kernel's receive stamp, minus the configured latency."""
    port = free_udp_port()
    rx = MocapReceiver(MocapConfig(listen=f"127.0.0.1:{port}", latency=0.01), kernel_stamps=True)
    try:
        if not rx.kernel_stamps:
            pytest.skip("no SO_TIMESTAMPNS here")
        time.sleep(0.05)  # the kernel turns receive stamping on shortly after the first request
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto(mocap(1000, 1.0, 0.0, 0.0), ("127.0.0.1", port))
            time.sleep(0.05)
            tx.sendto(mocap(2000, 2.0, 0.0, 0.0), ("127.0.0.1", port))
            time.sleep(0.05)
            now = 100.0
            samples = rx.poll(now)
        assert [s.x for s in samples] == [1.0, 2.0]  # not merged: different arrival times
        first, second = samples
        assert first.t <= now - 0.01 - 0.1 + 0.005
        assert second.t - first.t >= 0.045
        assert second.t <= now - 0.01 - 0.05 + 0.005
    finally:
        rx.close()


@pytest.mark.parametrize("kernel_stamps", [False, True])
def test_drain_reads_each_waiting_datagram_once_and_no_more(kernel_stamps):
    """poll(2) before each read: one read per datagram, none on an empty socket (no read that
    fails with EAGAIN, whose exception is the costlier part)."""
    rx = MocapReceiver(MocapConfig(listen=f"127.0.0.1:{free_udp_port()}"), kernel_stamps)
    sock, reads = rx.sock, []

    class Counting:  # the receiver's socket, its reads counted
        def recvfrom(self, n):
            reads.append(1)
            return sock.recvfrom(n)

        def recvmsg(self, n, ancillary):
            reads.append(1)
            return sock.recvmsg(n, ancillary)

    try:
        rx.sock = Counting()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i in range(3):
                tx.sendto(mocap(1000 * (i + 1), float(i), 0.0, 0.0), sock.getsockname())
            time.sleep(0.05)
            samples = rx.poll(100.0)
            assert len(reads) == 3 and [s.x for s in samples][-1] == 2.0
            assert rx.poll(101.0) == [] and len(reads) == 3
    finally:
        rx.sock = sock
        rx.close()
