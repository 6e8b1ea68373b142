"""Zenoh telemetry: schema, session config, the non-blocking publisher, commands and their ACL.

Everything on 127.0.0.1 with explicit free ports; every session and process is closed by a
fixture or a ``finally``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.core.commands import apply_command
from companion.core.config import FailsafeConfig
from companion.core.errors import ConfigError
from companion.core.flight import CycleOutput, Event, FlightCore, Mode
from companion.core.measurements import AttitudeSample, PositionSample
from companion.ground.command import send_command
from companion.ground.view import FleetView
from companion.service.config import TelemetryConfig, service_config_from_mapping
from companion.telemetry.messages import (
    SCHEMA_VERSION,
    TOPICS,
    SchemaError,
    a_hat_message,
    decode,
    encode,
    split_key,
    state_message,
)
from companion.telemetry.publisher import UNSUBSCRIBED_BATCH, ZenohTelemetry
from companion.telemetry.session import (
    access_control,
    open_session,
    session_config,
    vehicle_session_config,
)
from companion.telemetry.snapshot import CycleSnapshot
from lab.harness import free_tcp_port
from tests.e2e_helpers import wait_for

REPO = Path(__file__).resolve().parents[2]
RATE = 50.0


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def hovering_core() -> FlightCore:
    core = FlightCore()
    core.on_attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    core.on_position(PositionSample(0.0, 0.0, 0.0, 0.0))
    core.takeoff(0.0)
    return core


def cycle(core: FlightCore, k: int) -> CycleOutput:
    t = k * core.dt
    core.on_attitude(AttitudeSample(t, 0.01, -0.01, 0.0, 0.0, 0.0, 0.0))
    core.on_position(PositionSample(t, 0.0, 0.0, min(0.01 * k, 0.8)))
    return core.step(t)


def run_loop(tm, core: FlightCore, n: int, rate: float = RATE) -> dict:
    """A paced loop like the service's; returns the publish calls' costs and the elapsed time
    from the first cycle to the last (s)."""
    dt = 1.0 / rate
    costs, stamps = [], []
    next_t = time.perf_counter()
    for k in range(1, n + 1):
        out = cycle(core, k)
        stamps.append(time.perf_counter())
        t0 = time.perf_counter()
        tm.publish_cycle(CycleSnapshot.of(out, core))
        costs.append(time.perf_counter() - t0)
        next_t += dt
        time.sleep(max(next_t - time.perf_counter(), 0.0))
    return {"costs": costs, "elapsed": stamps[-1] - stamps[0]}


def queue_cycles(tm, core: FlightCore, ks, pause: float = 0.0) -> None:
    """Cycles ``ks`` as the service runs them: queued without a wake, then the loop goes idle."""
    for k in ks:
        tm.publish_cycle(CycleSnapshot.of(cycle(core, k), core), wake=False)
        tm.wake_if_queued()
        if pause:
            time.sleep(pause)


class RecordingPublisher:
    """A stand-in Zenoh publisher: a put that records the payload, and an undeclare."""

    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    def put(self, payload) -> None:
        self.payloads.append(payload)

    def undeclare(self) -> None:
        pass


def count_wakes(tm) -> list:
    """Record every wake of ``tm``'s publisher thread (one entry each) in the returned list."""
    wakes: list[float] = []
    wake = tm.wake
    tm.wake = lambda: (wakes.append(time.perf_counter()), wake())
    return wakes


def assert_kept_rate(res: dict, n: int, rate: float = RATE) -> None:
    """The loop ran all cycles on schedule: elapsed time within 10 % of n / rate, and no
    publish call as long as the stale-attitude failsafe's timeout (what a blocking publisher
    would trip: a stall of seconds).  The publish calls are held to it, not the loop's
    periods: a shared 2-core host alone can delay one period past it."""
    expected = (n - 1) / rate
    assert res["elapsed"] < 1.1 * expected + 0.05, res["elapsed"]
    assert max(res["costs"]) < FailsafeConfig().attitude_timeout, max(res["costs"])


@pytest.fixture
def vehicle_port() -> int:
    return free_tcp_port()


@pytest.fixture
def telemetry(vehicle_port):
    tm = ZenohTelemetry(TelemetryConfig(listen=(endpoint(vehicle_port),)), rate_hz=RATE)
    yield tm
    tm.close()


@pytest.fixture
def ground(vehicle_port):
    session = open_session(session_config(connect=[endpoint(vehicle_port)]))
    yield session
    session.close()


class Collector:
    """A subscriber that keeps (key, message) pairs; garbage is counted."""

    def __init__(self, session, key: str = "adaptive/*/**", sleep: float = 0.0) -> None:
        self.samples: list[tuple[str, dict]] = []
        self.bad = 0
        self.sleep = sleep
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        try:
            self.samples.append((str(sample.key_expr), decode(sample.payload.to_bytes())))
        except SchemaError:
            self.bad += 1
        if self.sleep:
            time.sleep(self.sleep)

    def topic(self, name: str) -> list[dict]:
        return [m for k, m in self.samples if k.endswith("/" + name)]


def connected(session) -> bool:
    return bool(session.info.peers_zid())


# -- schema ---------------------------------------------------------------------------------------
def test_state_message_round_trips_through_json():
    core = hovering_core()
    out = cycle(core, 1)
    msg = state_message("uav7", 12, out, 1.5)
    back = decode(encode(msg))
    assert back == json.loads(json.dumps(msg))
    assert back["v"] == SCHEMA_VERSION and back["vehicle"] == "uav7" and back["seq"] == 12
    assert back["beta"] == list(out.beta) and back["mode"] == "takeoff"
    scaled = [1.1 * x for x in core.controller.a_hat_flat]
    a = a_hat_message("uav7", 12, out.t, scaled, core.a0.ravel().tolist(), True)
    back = decode(encode(a))
    np.testing.assert_allclose(np.reshape(back["a_hat"], back["shape"]), core.a0 * 1.1)
    assert back["rel_dev"] == pytest.approx(0.1)
    assert "a_hat_0" in back


def test_non_finite_values_become_null_and_garbage_is_refused():
    raw = encode({"v": SCHEMA_VERSION, "x": math.nan, "y": [1.0, math.inf]})
    assert json.loads(raw) == {"v": SCHEMA_VERSION, "x": None, "y": [1.0, None]}
    for bad in (b"\xff\xfe", b"not json", b"[1, 2]", b'{"v": 99}', b'{"no": "version"}', b""):
        with pytest.raises(SchemaError):
            decode(bad)
    assert split_key("adaptive/v1/state") == ("adaptive", "v1", "state")
    assert split_key("adaptive/v1") is None and split_key("a/b/c/d") is None


# -- configuration -----------------------------------------------------------------------------
def test_default_session_config_is_loopback_peer_without_multicast():
    cfg = vehicle_session_config(TelemetryConfig())
    assert cfg["mode"] == "peer"
    assert cfg["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert cfg["scouting"]["multicast"]["enabled"] is False
    assert "access_control" not in cfg and "transport" not in cfg
    ground = session_config(connect=["tcp/127.0.0.1:7447"])
    assert ground["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"] and "listen" not in ground


def test_commands_need_authentication_in_the_config(tmp_path):
    with pytest.raises(ConfigError, match="commands_enabled"):
        service_config_from_mapping({"telemetry": {"commands_enabled": True}})
    with pytest.raises(ConfigError, match="auth_user"):
        service_config_from_mapping({"telemetry": {"auth_dictionary_file": "users.txt"}})
    with pytest.raises(ConfigError, match="tls_mtls"):
        service_config_from_mapping({"telemetry": {"tls_mtls": True}})
    with pytest.raises(ConfigError, match="endpoint"):
        service_config_from_mapping({"telemetry": {"listen": ["127.0.0.1:7447"]}})
    cfg = service_config_from_mapping(
        {
            "telemetry": {
                "commands_enabled": True,
                "auth_user": "vehicle",
                "auth_password_file": "pw",
                "auth_dictionary_file": "users",
                "command_users": ["ground"],
            }
        }
    ).telemetry
    acl = access_control(cfg, ["vehicle", "ground", "viewer"])
    assert acl["default_permission"] == "deny"
    command_policy = [p for p in acl["policies"] if p["rules"] == ["command"]]
    assert command_policy and command_policy[0]["subjects"] == ["command-users"]
    users = {s["id"]: s for s in acl["subjects"]}
    assert users["command-users"]["usernames"] == ["ground"]


# -- publishing -----------------------------------------------------------------------------------
def test_every_topic_arrives_with_contiguous_state_samples(telemetry, ground):
    col = Collector(ground)
    assert wait_for(lambda: connected(ground), 5.0)
    time.sleep(0.3)
    core = hovering_core()
    n = 100
    res = run_loop(telemetry, core, n)
    telemetry.publish_event(Event(2.0, "adaptation", "enabled"))
    assert wait_for(lambda: len(col.topic("state")) >= n and col.topic("events"), 3.0)
    seqs = [m["seq"] for m in col.topic("state")]
    assert seqs == list(range(1, n + 1))
    assert {k.split("/")[-1] for k, _ in col.samples} == set(TOPICS)
    first = col.topic("a_hat")[0]
    assert "a_hat_0" in first and first["rel_dev"] == pytest.approx(0.0, abs=1e-6)
    assert col.topic("events")[-1]["kind"] == "adaptation"
    timing = col.topic("timing")[-1]
    assert timing["period_p50_ms"] == pytest.approx(20.0, abs=5.0)
    assert 0.0 < timing["cpu_percent"] < 100.0 * os.cpu_count()  # this process's CPU
    assert col.topic("health")[-1]["failsafe"] is None
    assert col.bad == 0
    costs = np.asarray(res["costs"]) * 1e6
    print(f"\npublish_cycle cost: p50 {np.percentile(costs, 50):.1f} us, "
          f"p99 {np.percentile(costs, 99):.1f} us (measured, not asserted)")  # fmt: skip


def test_decimation_publishes_every_nth_cycle(vehicle_port, ground):
    cfg = TelemetryConfig(listen=(endpoint(vehicle_port),), decimation=5)
    tm = ZenohTelemetry(cfg, rate_hz=RATE)
    try:
        col = Collector(ground)
        assert wait_for(lambda: connected(ground), 5.0)
        time.sleep(0.3)
        run_loop(tm, hovering_core(), 50, rate=200.0)
        assert wait_for(lambda: len(col.topic("state")) >= 10, 3.0)
        assert [m["seq"] for m in col.topic("state")] == list(range(5, 51, 5))
    finally:
        tm.close()


def test_the_loop_wakes_the_publisher_only_while_a_ground_subscribes(telemetry, ground):
    """No subscriber: the loop wakes the publisher once per batch of UNSUBSCRIBED_BATCH
    cycles (and the publisher's own idle wake drains a partial one).  A subscriber: every
    cycle is woken for, at once; it leaves: back to batches."""
    wakes = count_wakes(telemetry)
    core = hovering_core()

    def loop(n: int, first: int) -> None:
        queue_cycles(telemetry, core, range(first, first + n))

    batch = UNSUBSCRIBED_BATCH
    assert wait_for(lambda: connected(ground), 5.0)
    assert not telemetry.subscribed
    loop(batch - 1, 1)
    assert wakes == []
    loop(1, batch)
    assert len(wakes) == 1  # the batch is full: one wake as the loop goes idle
    loop(10, batch + 1)
    assert len(wakes) == 1
    n = batch + 10
    assert wait_for(lambda: telemetry.stats.cycles == n, 2.0)  # the idle wake drained the rest
    assert telemetry.stats.queue_drops == 0
    col = Collector(ground, key="adaptive/*/state")
    assert wait_for(lambda: telemetry.subscribed, 3.0)
    del wakes[:]
    loop(20, n + 1)
    assert len(wakes) == 20
    assert wait_for(lambda: len(col.topic("state")) == 20, 3.0)
    assert [m["seq"] for m in col.topic("state")] == list(range(n + 1, n + 21))
    col.sub.undeclare()
    assert wait_for(lambda: not telemetry.subscribed, 3.0)
    del wakes[:]
    loop(5, n + 21)
    assert wakes == []


def test_a_subscriber_through_a_router_is_seen_in_client_mode(vehicle_port):
    """The field setting: vehicle and ground are Zenoh clients of a router.  The vehicle still
    learns that a ground subscriber matches (and that it left)."""
    router_cfg = session_config(listen=[endpoint(vehicle_port)])
    router = open_session({**router_cfg, "mode": "router"})
    tm = ground = None
    try:
        cfg = TelemetryConfig(mode="client", listen=(), connect=(endpoint(vehicle_port),))
        tm = ZenohTelemetry(cfg, rate_hz=RATE)
        assert not tm.subscribed
        ground = open_session(session_config(mode="client", connect=[endpoint(vehicle_port)]))
        Collector(ground)
        assert wait_for(lambda: tm.subscribed, 5.0)
        ground.close()
        ground = None
        assert wait_for(lambda: not tm.subscribed, 5.0)
    finally:
        for obj in (ground, tm, router):
            if obj is not None:
                obj.close()


def test_unsubscribed_batches_never_fill_a_small_queue(vehicle_port):
    tm = ZenohTelemetry(TelemetryConfig(listen=(endpoint(vehicle_port),), queue_size=16))
    try:
        assert not tm.subscribed
        core = hovering_core()
        queue_cycles(tm, core, range(1, 41), pause=0.002)  # it drains a batch meanwhile
        assert wait_for(lambda: tm.stats.cycles == 40, 2.0)
        assert tm.stats.queue_drops == 0
    finally:
        tm.close()


def test_messages_nobody_subscribes_to_are_not_built(vehicle_port):
    """With no subscriber matching a topic its cycle messages are neither built nor put (the
    cycles are still counted); a topic that gains a subscriber is published from then on."""
    tm = ZenohTelemetry(TelemetryConfig(listen=(endpoint(vehicle_port),)), rate_hz=RATE)

    real, tm._pubs = tm._pubs, {topic: RecordingPublisher() for topic in TOPICS}
    try:
        assert not tm.subscribed
        core = hovering_core()
        queue_cycles(tm, core, range(1, 31))
        assert wait_for(lambda: tm.stats.cycles == 30, 2.0)
        assert all(not pub.payloads for pub in tm._pubs.values())
        assert tm.stats.published == 0 and tm.stats.unsubscribed_skips >= 3 * 30
        tm._on_matching("state", True)
        queue_cycles(tm, core, range(31, 36))
        assert wait_for(lambda: len(tm._pubs["state"].payloads) == 5, 2.0)
        assert [decode(p)["seq"] for p in tm._pubs["state"].payloads] == list(range(31, 36))
        assert not tm._pubs["command_u"].payloads and not tm._pubs["a_hat"].payloads
    finally:
        tm._pubs = real
        tm.close()


def test_without_the_matching_api_every_cycle_wakes_the_publisher():
    """A Zenoh whose publishers have no matching status: the loop wakes the publisher every
    cycle (as if a ground station were subscribed), and everything is put."""

    class Session:
        def __init__(self) -> None:
            self.pubs: dict[str, RecordingPublisher] = {}

        def declare_publisher(self, key, **_):
            return self.pubs.setdefault(key.rsplit("/", 1)[-1], RecordingPublisher())

    session = Session()
    tm = ZenohTelemetry(TelemetryConfig(), rate_hz=RATE, session=session)
    try:
        assert tm.subscribed
        wakes = count_wakes(tm)
        queue_cycles(tm, hovering_core(), range(1, 6))
        assert len(wakes) == 5
        assert wait_for(lambda: len(session.pubs["state"].payloads) == 5, 2.0)
    finally:
        tm.close()


def test_loop_keeps_its_rate_with_the_ground_absent(telemetry):
    res = run_loop(telemetry, hovering_core(), 100)
    assert_kept_rate(res, 100)


def test_loop_keeps_its_rate_when_the_network_blocks(vehicle_port):
    """Even a put that never returns (a wedged network) costs the loop nothing: the publisher
    thread is stuck, the queue drops its oldest items and counts them."""
    tm = ZenohTelemetry(TelemetryConfig(listen=(endpoint(vehicle_port),), queue_size=16))
    release = threading.Event()

    class Stuck:
        def put(self, payload) -> None:
            release.wait(10.0)

        def undeclare(self) -> None:
            pass

    tm._pubs = {topic: Stuck() for topic in TOPICS}
    for topic in TOPICS:  # a ground station subscribed (else nothing is built or put)
        tm._on_matching(topic, True)
    try:
        res = run_loop(tm, hovering_core(), 100)
        assert_kept_rate(res, 100)
        assert tm.stats.queue_drops >= 100 - 16 - 2
    finally:
        release.set()
        tm.close()


SUBSCRIBER = textwrap.dedent(
    """
    import sys, time, zenoh, json
    cfg = {"mode": "peer", "connect": {"endpoints": [sys.argv[1]]},
           "scouting": {"multicast": {"enabled": False}}}
    s = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
    slow = float(sys.argv[2])
    def cb(sample):
        time.sleep(slow)
    sub = s.declare_subscriber("adaptive/**", cb)
    print("ready", flush=True)
    while True:
        time.sleep(1)
    """
)


@pytest.fixture
def subscriber_process(vehicle_port):
    procs = []

    def start(slow: float) -> subprocess.Popen:
        p = subprocess.Popen(
            [sys.executable, "-c", SUBSCRIBER, endpoint(vehicle_port), str(slow)],
            stdout=subprocess.PIPE,
            text=True,
        )
        procs.append(p)
        assert p.stdout.readline().strip() == "ready"
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=5)


def test_loop_keeps_its_rate_with_a_slow_ground(telemetry, subscriber_process):
    subscriber_process(0.2)  # 5 samples/s against ~300 published per second
    time.sleep(0.5)
    res = run_loop(telemetry, hovering_core(), 150)
    assert_kept_rate(res, 150)


def test_loop_keeps_its_rate_when_the_ground_is_killed_mid_flight(telemetry, subscriber_process):
    proc = subscriber_process(0.0)
    time.sleep(0.5)
    core = hovering_core()
    timer = threading.Timer(1.0, lambda: os.kill(proc.pid, signal.SIGKILL))
    timer.start()
    try:
        res = run_loop(telemetry, core, 150)
    finally:
        timer.cancel()
    assert proc.wait(timeout=5) == -signal.SIGKILL
    assert_kept_rate(res, 150)
    assert telemetry._thread.is_alive()


def test_garbage_on_the_telemetry_keys_crashes_neither_side(telemetry, ground):
    fleet = FleetView()
    sub = ground.declare_subscriber(
        "adaptive/**", lambda s: fleet.update(str(s.key_expr), s.payload.to_bytes(), time.time())
    )
    assert wait_for(lambda: connected(ground), 5.0)
    time.sleep(0.3)
    for key in ("adaptive/vehicle1/state", "adaptive/vehicle1/a_hat", "adaptive/x/y/z"):
        for payload in (b"\x00\xff garbage", b"[]", b'{"v": 1, "beta": "no"}', b'{"v": 7}'):
            ground.put(key, payload)
    telemetry.session.put("adaptive/vehicle1/health", b"{{{")  # the vehicle side too
    run_loop(telemetry, hovering_core(), 20)
    assert wait_for(lambda: "vehicle1" in fleet.vehicles and fleet.bad >= 9, 3.0)
    assert telemetry._thread.is_alive()
    sub.undeclare()


# -- commands -------------------------------------------------------------------------------------
def serve_commands(tm: ZenohTelemetry, core: FlightCore, stop: threading.Event) -> None:
    """What the service does between cycles: poll, apply, reply."""
    k = 0
    while not stop.is_set():
        k += 1
        out = cycle(core, k)
        tm.publish_cycle(CycleSnapshot.of(out, core))
        for cmd, reply in tm.poll_commands():
            ok, message = apply_command(core, out.t, cmd)
            reply(ok, message)
        time.sleep(1.0 / RATE)


@pytest.fixture
def auth_files(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("vehicle:vehicle-secret\nground:ground-secret\nviewer:viewer-secret\n")
    (tmp_path / "vehicle.pw").write_text("vehicle-secret\n")
    (tmp_path / "ground.pw").write_text("ground-secret\n")
    return tmp_path


@pytest.fixture
def commanded_vehicle(vehicle_port, auth_files):
    cfg = TelemetryConfig(
        listen=(endpoint(vehicle_port),),
        commands_enabled=True,
        auth_user="vehicle",
        auth_password_file=str(auth_files / "vehicle.pw"),
        auth_dictionary_file=str(auth_files / "users.txt"),
        command_users=("ground",),
    )
    cfg.validate()
    tm = ZenohTelemetry(cfg, rate_hz=RATE)
    core = hovering_core()
    stop = threading.Event()
    th = threading.Thread(target=serve_commands, args=(tm, core, stop), daemon=True)
    th.start()
    yield tm, core
    stop.set()
    th.join(timeout=2)
    tm.close()


def station(port: int, user: str = "", password: str = ""):
    return open_session(session_config(connect=[endpoint(port)], user=user, password=password))


def test_authorized_command_acts_and_is_acknowledged(commanded_vehicle, vehicle_port):
    tm, core = commanded_vehicle
    assert not core.adaptation_enabled
    s = station(vehicle_port, "ground", "ground-secret")
    try:
        assert wait_for(lambda: connected(s), 5.0)
        time.sleep(0.3)
        res = send_command(s, "adaptive", "vehicle1", {"cmd": "adapt", "on": True}, timeout=3.0)
        assert res.exit_code == 0, res
        assert res.replies[0]["ok"] is True and res.replies[0]["cmd"] == "adapt"
        assert core.adaptation_enabled
        bad = send_command(s, "adaptive", "vehicle1", {"cmd": "setpoint", "x": 0}, timeout=3.0)
        assert bad.replies[0]["ok"] is False and "'y'" in bad.replies[0]["message"]
    finally:
        s.close()


@pytest.mark.parametrize(
    "user,password,can_watch",
    [("viewer", "viewer-secret", True), ("ground", "wrong", False), ("", "", False)],
    ids=["not-a-command-user", "wrong-password", "no-credentials"],
)
def test_unauthorized_command_is_refused(
    commanded_vehicle, vehicle_port, user, password, can_watch
):
    tm, core = commanded_vehicle
    s = station(vehicle_port, user, password)
    try:
        col = Collector(s)
        time.sleep(1.0)
        res = send_command(s, "adaptive", "vehicle1", {"cmd": "adapt", "on": True}, timeout=1.5)
        assert res.replies == [] and res.exit_code == 3
        assert not core.adaptation_enabled
        assert tm.stats.commands_received == 0  # the query never reached the vehicle
        assert bool(col.topic("state")) is can_watch
    finally:
        s.close()


def test_garbage_commands_get_error_replies_and_the_vehicle_keeps_serving(
    commanded_vehicle, vehicle_port
):
    tm, core = commanded_vehicle
    s = station(vehicle_port, "ground", "ground-secret")
    try:
        assert wait_for(lambda: connected(s), 5.0)
        time.sleep(0.3)
        for payload in (b"\xff\x00", b"{", b"[1]", b'{"cmd": "fly-away"}', b"x" * 5000, None):
            replies = list(s.get("adaptive/vehicle1/command", payload=payload, timeout=2.0))
            assert replies and replies[0].ok is not None
            assert decode(replies[0].ok.payload.to_bytes())["ok"] is False
        s.put("adaptive/vehicle1/command", b"garbage put")  # not a query: ignored
        res = send_command(s, "adaptive", "vehicle1", {"cmd": "status"}, timeout=3.0)
        assert res.exit_code == 0 and res.replies[0]["message"] == f"mode {core.mode.value}"
        assert tm.stats.commands_malformed == 6
    finally:
        s.close()


def test_commands_off_by_default(telemetry, ground):
    assert wait_for(lambda: connected(ground), 5.0)
    time.sleep(0.3)
    res = send_command(ground, "adaptive", "vehicle1", {"cmd": "status"}, timeout=1.0)
    assert res.exit_code == 3 and telemetry._queryable is None


def test_mode_value_strings():
    assert str(Mode.HOLD) == "hold"


# -- mutual TLS: certificate common names --------------------------------------------------------
def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


@pytest.fixture(scope="module")
def certificates(tmp_path_factory):
    """A test CA and certificates for vehicle1, ground and intruder (EC P-256, SAN 127.0.0.1)."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    d = tmp_path_factory.mktemp("tls")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=test-ca", cwd=d)  # fmt: skip
    (d / "ext.cnf").write_text(
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
    )
    for name in ("vehicle1", "ground", "intruder"):
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}", cwd=d)  # fmt: skip
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                 "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "ext.cnf",
                 cwd=d)  # fmt: skip
    return d


def tls_station(port: int, certs: Path, name: str | None):
    files = {"tls_cert": str(certs / f"{name}.pem"), "tls_key": str(certs / f"{name}.key")}
    return open_session(
        session_config(
            connect=[f"tls/127.0.0.1:{port}"],
            tls_root_ca=str(certs / "ca.pem"),
            tls_mtls=name is not None,
            **(files if name else {}),
        )
    )


def test_mutual_tls_command_authorized_by_certificate_common_name(certificates, vehicle_port):
    c = certificates
    cfg = TelemetryConfig(
        listen=(f"tls/127.0.0.1:{vehicle_port}",),
        commands_enabled=True,
        tls_root_ca=str(c / "ca.pem"),
        tls_cert=str(c / "vehicle1.pem"),
        tls_key=str(c / "vehicle1.key"),
        tls_mtls=True,
        command_cert_common_names=("ground",),
    )
    cfg.validate()
    tm = ZenohTelemetry(cfg, rate_hz=RATE)
    core = hovering_core()
    stop = threading.Event()
    th = threading.Thread(target=serve_commands, args=(tm, core, stop), daemon=True)
    th.start()
    sessions = []
    try:
        for name, expect in (("intruder", 3), ("ground", 0)):
            s = tls_station(vehicle_port, c, name)
            sessions.append(s)
            assert wait_for(lambda s=s: connected(s), 5.0), name  # both are valid TLS peers
            time.sleep(0.3)
            res = send_command(s, "adaptive", "vehicle1", {"cmd": "adapt", "on": True}, 1.5)
            assert res.exit_code == expect, (name, res)
            assert core.adaptation_enabled is (name == "ground")
        anonymous = tls_station(vehicle_port, c, None)  # no client certificate: no session
        sessions.append(anonymous)
        time.sleep(0.5)
        assert not connected(anonymous)
    finally:
        for s in sessions:
            s.close()
        stop.set()
        th.join(timeout=2)
        tm.close()


# -- refusals are logged ---------------------------------------------------------------------------
def test_refused_commands_are_logged_at_most_once_a_period(caplog):
    import logging

    from companion.telemetry.publisher import RefusalLog

    now = [100.0]
    logger = logging.getLogger("test.refusals")
    r = RefusalLog(logger, period=10.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="test.refusals"):
        r.note("malformed", "not JSON")
        for _ in range(50):
            now[0] += 0.1
            r.note("malformed", "not JSON")
        r.note("busy", "adapt")
        assert len(caplog.records) == 1 and "1 malformed" in caplog.records[0].getMessage()
        now[0] += 10.0
        r.note("malformed", "no 'cmd'")
        assert len(caplog.records) == 2
        assert "51 malformed" in caplog.records[1].getMessage()  # 50 held back, and this one
        assert "1 busy" in caplog.records[1].getMessage()
        r.flush()
        assert len(caplog.records) == 2  # nothing pending
        r.note("busy", "adapt")
        r.flush()
        assert len(caplog.records) == 3 and "1 busy" in caplog.records[2].getMessage()
    assert r.total == {"malformed": 52, "busy": 2}


def test_garbage_command_queries_are_logged_and_counted(commanded_vehicle, vehicle_port, caplog):
    import logging

    tm, _ = commanded_vehicle
    s = station(vehicle_port, "ground", "ground-secret")
    try:
        assert wait_for(lambda: connected(s), 5.0)
        time.sleep(0.3)
        with caplog.at_level(logging.WARNING, logger="companion.telemetry.publisher"):
            for payload in (b"\xff\x00", b"{", b'{"cmd": "fly-away"}'):
                list(s.get("adaptive/vehicle1/command", payload=payload, timeout=2.0))
            refused = [r for r in caplog.records if "refused command" in r.getMessage()]
        assert len(refused) == 1 and "1 malformed" in refused[0].getMessage()
        assert tm.refusals.total == {"malformed": 3} and tm.stats.commands_malformed == 3
    finally:
        s.close()


_VEHICLE = """
import sys, time
from companion.service.config import TelemetryConfig
from companion.telemetry.publisher import make_telemetry
d, port = sys.argv[1], int(sys.argv[2])
cfg = TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",), commands_enabled=True,
                      auth_user="vehicle", auth_password_file=f"{d}/vehicle.pw",
                      auth_dictionary_file=f"{d}/users.txt", command_users=("ground",))
tm = make_telemetry(cfg, 50.0)
print("ready", flush=True)
time.sleep(float(sys.argv[3]))
tm.close()
"""


def test_sessions_zenoh_refuses_are_in_the_vehicles_log(auth_files, vehicle_port):
    """The vehicle process (make_telemetry, authentication on) has Zenoh log each session it
    refuses (a wrong password) and accepts, on its stdout: the journal of the unit."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("RUST_LOG", None)
    vehicle = subprocess.Popen(
        [sys.executable, "-c", _VEHICLE, str(auth_files), str(vehicle_port), "6"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    try:
        assert vehicle.stdout.readline().strip() == "ready"
        bad = station(vehicle_port, "ground", "wrong")
        time.sleep(1.0)
        assert not connected(bad)
        bad.close()
        good = station(vehicle_port, "ground", "ground-secret")
        assert wait_for(lambda: connected(good), 5.0)
        good.close()
        out, _ = vehicle.communicate(timeout=20)
    finally:
        if vehicle.poll() is None:
            vehicle.kill()
            vehicle.wait(timeout=5)
    assert "Invalid password" in out, out[-2000:]
    assert "New transport link accepted" in out
    assert "\x1b[" not in out  # no colour codes in the journal
