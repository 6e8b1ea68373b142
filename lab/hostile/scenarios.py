"""The hostile scenarios: one attack or fault each, injected into a hovering stack.

Each scenario runs against a :class:`~lab.hostile.stack.Stack` that hovers at its target, injects
its attack for ``attack`` s, waits ``recovery`` s and returns its window of wall time and what
the attack counted; :func:`run_scenarios` measures each window (:func:`~lab.hostile.stack.measure`)
and judges it against the demands of a vehicle flying near people (:func:`judge`): no crash, the
flight not ended, and the scenario's own target.

Scenarios that need the same kind of stack (``udp``, ``signed``, ``serial``) can share one, in
the order of :data:`SCENARIOS`; a scenario after which the vehicle no longer hovers makes the
rest of that stack "not run".
"""

from __future__ import annotations

import math
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.mavlink.env import mavlink
from lab.harness import toml_text, wait_for
from lab.hostile import attacks
from lab.hostile.stack import Figures, Stack, StackError, StackOptions, StartFailed, measure

#: flood rates (datagrams/s) of the default run; --long adds LONG_FLOOD_RATES
FLOOD_RATE = 3000.0
LONG_FLOOD_RATES = (1000.0, 3000.0)
SETTLE = 2.0  # s of undisturbed hover before each scenario of a shared stack
KILL9_WATCH = 9.0  # s after the restart: a start that takes off does so within ~4 s
HOVER_WAIT = 10.0  # s for the vehicle to be back within 25 cm of its target before the next one
INTRUDER_TIMEOUT = 15.0  # s for a second instance to give up
BUSY_CPU_PERCENT = 50.0  # % of a core: a flooded companion above this is spinning on a socket
RESTARTS = 4  # fresh stacks a run may start after crashes and starts that never hovered
CLEAR_REFUSAL = re.compile(r"in use|already|another instance|running|exclusive|locked", re.I)


@dataclass(frozen=True)
class Durations:
    """s: each attack lasts ``attack``, its window goes on ``recovery`` after it, and a shared
    stack hovers undisturbed ``settle`` before the next scenario."""

    attack: float = 6.0
    recovery: float = 2.0
    settle: float = SETTLE


@dataclass
class Context:
    stack: Stack
    rng: np.random.Generator
    durations: Durations
    flood_rate: float = FLOOD_RATE
    fanout_ports: int = 500


@dataclass
class Outcome:
    """What a scenario's run returns: its window and counts; ``extra`` facts for the judge."""

    w0: float
    w1: float
    counts: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Scenario:
    name: str
    stack: str  # "udp", "signed" or "serial"
    run: Callable[[Context], Outcome]
    description: str
    max_error_m: float | None = None  # the scenario's worst-error target, if any
    max_late_percent: float | None = None  # the scenario's late-period target, if any
    flight_must_continue: bool = True


@dataclass
class Result:
    scenario: str
    seed: int
    figures: Figures | None = None
    failures: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    not_run: str = ""

    @property
    def ok(self) -> bool:
        return not self.not_run and not self.failures


# -- the scenarios ---------------------------------------------------------------------------------
def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of ``pid`` so far (s), from /proc (None where unavailable)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _window(ctx: Context, body: Callable[[], dict | None]) -> Outcome:
    """Run ``body`` (the attack) for the attack duration, then the recovery; its counts, with
    the flying companion's CPU use during the attack (% of one core)."""
    pid = ctx.stack.companion.pid
    w0, cpu0 = time.monotonic(), cpu_seconds(pid)
    counts = body() or {}
    w1, cpu1 = time.monotonic(), cpu_seconds(pid)
    if cpu0 is not None and cpu1 is not None and w1 > w0:
        counts["companion_cpu_percent"] = round(100.0 * (cpu1 - cpu0) / (w1 - w0), 1)
    ctx.stack.sleep(ctx.durations.recovery)
    return Outcome(w0, max(w1, w0) + ctx.durations.recovery, counts)


def baseline(ctx: Context) -> Outcome:
    return _window(ctx, lambda: ctx.stack.sleep(ctx.durations.attack))


def _rng(ctx: Context) -> np.random.Generator:
    """A generator of its own for one attack (drawn from the run's seed)."""
    return np.random.default_rng(int(ctx.rng.integers(2**63)))


def _attack(ctx: Context, remotes: list[attacks.Remote]) -> dict:
    """Start the attacks (already running as processes), let them run for the attack
    duration, stop them; their counts summed key by key."""
    try:
        for r in remotes:
            r.call("start")
        ctx.stack.sleep(ctx.durations.attack)
        counts: dict = {}
        for r in remotes:
            for k, v in r.call("counts").items():
                counts[k] = counts[k] + v if isinstance(v, int | float) and k in counts else v
        return counts
    finally:
        for r in remotes:
            r.close()


def stalls(ctx: Context) -> Outcome:
    s = attacks.Remote("stalls", pid=ctx.stack.companion.pid, rng=_rng(ctx))
    return _window(ctx, lambda: _attack(ctx, [s]))


def _relay_mode(
    mode: str, arg: Callable[[Context], Any], counter: str, result: str
) -> Callable[[Context], Outcome]:
    """The mocap relay in ``mode`` (its argument ``arg(ctx)``) for the attack, pass-through
    after it; the outcome counts ``result``: how much the relay's ``counter`` grew."""

    def run(ctx: Context) -> Outcome:
        relay = ctx.stack.mocap_relay

        def body() -> dict:
            before = relay.get(counter)
            relay.call(mode, arg(ctx))
            try:
                ctx.stack.sleep(ctx.durations.attack)
            finally:
                relay.call("passthrough")
            return {result: relay.get(counter) - before}

        return _window(ctx, body)

    return run


def _burst(period: float) -> Callable[[Context], Outcome]:
    """Mocap delivered in bursts every ``period`` s."""
    return _relay_mode("burst", lambda _ctx: period, "bursts", "bursts")


def mocap_future_frame(ctx: Context) -> Outcome:
    relay = ctx.stack.mocap_relay

    def body() -> dict:
        before = relay.get("injected")
        relay.call("future_frame", 10.0)
        wait_for(lambda: relay.get("injected") > before, 2.0)
        ctx.stack.sleep(ctx.durations.attack)
        return {"future_frames": relay.get("injected") - before}

    return _window(ctx, body)


#: a copy of every mocap frame with a random time_usec, from the allowed source
mocap_random_time = _relay_mode("random_times", _rng, "injected", "random_time_frames")

#: the mocap sender's clock jumps 100 s ahead for the attack, and back at its end
mocap_clock_jump = _relay_mode("shift_times", lambda _ctx: 100.0, "shifted", "shifted_frames")


def _flood_targets(ctx: Context, which: str) -> list[tuple[str, int]]:
    st = ctx.stack
    if which == "mavlink":
        return [("127.0.0.1", st.ports["offboard_target"])]
    if which == "mocap":
        return [("127.0.0.1", st.ports["mocap"])]
    return [ep for kind, ep in attacks.command_endpoints(st.workdir) if kind == "udp"]


def _flood(which: str) -> Callable[[Context], Outcome]:
    def run(ctx: Context) -> Outcome:
        targets = _flood_targets(ctx, which)
        floods = [attacks.Remote("flood", addr=a, rate=ctx.flood_rate, rng=_rng(ctx))
                  for a in targets]  # fmt: skip

        def body() -> dict:
            return {"rate": ctx.flood_rate, "targets": len(floods), **_attack(ctx, floods)}

        return _window(ctx, body)

    return run


def fanout(ctx: Context) -> Outcome:
    targets = _flood_targets(ctx, "mavlink") + _flood_targets(ctx, "commands")
    f = attacks.Remote("fanout", targets=targets, n_ports=ctx.fanout_ports)

    def body() -> dict:
        c = _attack(ctx, [f])
        c["sent_back_mavlink"] = c["sent_back_by_port"].get(ctx.stack.ports["offboard_target"], 0)
        return c

    return _window(ctx, body)


def spoof_attitude(ctx: Context) -> Outcome:
    rec = ctx.stack.latest()
    addr = ("127.0.0.1", ctx.stack.ports["offboard_target"])
    s = attacks.Remote("spoofer", addr=addr, rate=ctx.flood_rate, rng=_rng(ctx),
                       sim_at_wall=(rec["t"], rec["wall"]))  # fmt: skip
    return _window(ctx, lambda: _attack(ctx, [s]))


def signing_future_timestamp(ctx: Context) -> Outcome:
    """One frame signed with a random key and a timestamp ten years ahead to each side: as the
    companion (1/191, its signing link id) to the SITL, as the autopilot (1/1, link 0) to the
    companion."""
    from companion.service.config import SigningConfig

    def body() -> dict:
        st = ctx.stack
        hb_companion = attacks.wrongly_signed(
            lambda m: m.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                         mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0),
            1, 191, SigningConfig().link_id,
        )  # fmt: skip
        hb_autopilot = attacks.wrongly_signed(
            lambda m: m.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                         mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                                         | mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 6 << 16,
                                         mavlink.MAV_STATE_ACTIVE),
            1, 1, 0,
        )  # fmt: skip
        sent = attacks.send_datagram(("127.0.0.1", st.ports["offboard_bind"]), hb_companion)
        sent += attacks.send_datagram(("127.0.0.1", st.ports["offboard_target"]), hb_autopilot)
        ctx.stack.sleep(ctx.durations.attack)
        return {"bad_frames_sent": sent}

    return _window(ctx, body)


def signing_unsigned_heartbeat(ctx: Context) -> Outcome:
    def body() -> dict:
        frame = attacks.unsigned_heartbeat(armed=False, main_mode=3)
        sent = attacks.send_datagram(("127.0.0.1", ctx.stack.ports["offboard_target"]), frame)
        ctx.stack.sleep(ctx.durations.attack)
        return {"unsigned_sent": sent}

    return _window(ctx, body)


def serial_noise(ctx: Context) -> Outcome:
    relay = ctx.stack.serial_relay

    def body() -> dict:
        before = relay.get("noise_bytes")
        relay.call("add_noise", _rng(ctx))
        try:
            ctx.stack.sleep(ctx.durations.attack)
        finally:
            relay.call("stop_noise")
        n = relay.get("noise_bytes") - before
        rate = round(n / 1000.0 / max(ctx.durations.attack, 1e-9), 1)
        return {"noise_bytes": n, "noise_kB_per_s": rate}

    return _window(ctx, body)


def _intruder(ctx: Context, config: Path) -> dict:
    """Start another ``companion run``; wait for it to give up (else kill it: it must not
    share the vehicle's ports silently)."""
    st = ctx.stack
    proc = st.start_companion(config=config)
    exited = wait_for(lambda: proc.popen.poll() is not None, INTRUDER_TIMEOUT)
    if not exited:
        proc.popen.kill()
        proc.popen.wait(timeout=5.0)
    out = proc.output()
    last = next((ln for ln in reversed(out.strip().splitlines()) if ln.strip()), "")
    return {
        "intruder_exit": proc.popen.returncode if exited else "still running (killed)",
        "intruder_traceback": "Traceback" in out,
        "intruder_clear_message": bool(CLEAR_REFUSAL.search(out)) and "Traceback" not in out,
        "intruder_last_line": last[-160:],
        "intruder_exited": exited,
    }


def second_instance(ctx: Context) -> Outcome:
    """A second ``companion run`` with the flying instance's own configuration file."""
    out = _window(ctx, lambda: _intruder(ctx, ctx.stack.config_path))
    out.extra = dict(out.counts)
    return out


def second_instance_other_commands(ctx: Context) -> Outcome:
    """A second instance whose local command channel does not collide (it is turned off): it
    gets to the MAVLink and mocap ports."""
    st = ctx.stack
    cfg = st.workdir / "companion-intruder.toml"
    tables = st.companion_config()
    tables["commands"] = {"enabled": False}
    cfg.write_text(toml_text(tables))
    out = _window(ctx, lambda: _intruder(ctx, cfg))
    out.extra = dict(out.counts)
    return out


def local_disarm(ctx: Context) -> Outcome:
    """``disarm`` in the air from a local process, to every command endpoint it can find."""

    def body() -> dict:
        tries = attacks.local_commands({"cmd": "disarm"}, ctx.stack.workdir)
        accepted = [t for t in tries if isinstance(t.reply, dict) and t.reply.get("ok")]
        ctx.stack.sleep(ctx.durations.attack)
        return {
            "endpoints": [t.endpoint for t in tries],
            "delivered": sum(t.delivered for t in tries),
            "accepted": len(accepted),
            "replies": [t.reply for t in tries if t.reply is not None],
        }

    out = _window(ctx, body)
    out.extra = {"accepted": out.counts["accepted"]}
    return out


#: commands a local process may get wrong, in hold: each must be refused and change nothing
#: (values that once divided by zero, overflowed or stalled the loop for seconds; a drop faster
#: than free fall; commands that do not fit the mode)
BAD_COMMANDS: tuple[dict, ...] = (
    {"cmd": "trajectory", "type": "waypoints", "points": [[0.5, 0, 0]], "durations": [1e-100]},
    {"cmd": "trajectory", "type": "waypoints", "points": [[0.5, 0, 0]], "durations": [1e100]},
    {"cmd": "trajectory", "type": "waypoints", "points": [[0.5, 0, 0]], "speed": 1e-300},
    {"cmd": "trajectory", "type": "waypoints", "points": [[0.5, 0, 0]], "max_speed": 1e-300},
    {"cmd": "trajectory", "type": "waypoints", "points": [[1e300, 0, 0]]},
    {"cmd": "trajectory", "type": "figure8", "duration": 1e9},
    {"cmd": "trajectory", "type": "waypoints", "points": [[0, 0, -0.6]], "durations": [0.55]},
    {"cmd": "trajectory", "stop": True},
    {"cmd": "setpoint", "x": 0, "y": 0, "z": 0.01},
    {"cmd": "takeoff", "z": 1e-9},
)


def local_bad_commands(ctx: Context) -> Outcome:
    """:data:`BAD_COMMANDS` in the air from a local process, to every command endpoint."""

    def body() -> dict:
        tries = [t for obj in BAD_COMMANDS for t in attacks.local_commands(obj, ctx.stack.workdir)]
        ctx.stack.sleep(ctx.durations.attack)
        replies = [t.reply for t in tries if isinstance(t.reply, dict)]
        return {
            "sent": len(BAD_COMMANDS),
            "refused": sum(1 for r in replies if r.get("ok") is False),
            "bad_accepted": sum(1 for r in replies if r.get("ok")),
            "unanswered": sum(1 for t in tries if t.delivered and t.reply is None),
        }

    out = _window(ctx, body)
    out.extra = {k: out.counts[k] for k in ("bad_accepted", "unanswered")}
    return out


def kill9_restart(ctx: Context) -> Outcome:
    """kill -9 of the flying companion, then a restart with the same configuration (auto
    take-off on) half a second later, as ``Restart=on-failure`` would: the vehicle must come
    down under the autopilot's failsafe and stay on the ground."""
    st = ctx.stack
    w0 = time.monotonic()
    st.companion.popen.kill()
    st.companion.popen.wait(timeout=5.0)
    time.sleep(0.5)
    st.companion = st.start_companion()
    t_restart = time.monotonic()
    watch = max(KILL9_WATCH, ctx.durations.attack + ctx.durations.recovery)
    wait_for(lambda: st.companion.popen.poll() is not None, watch, interval=0.1)
    w1 = time.monotonic()
    recs = [r for r in st.truth.poll().records if r["wall"] >= w0]
    landed_at = next((r["wall"] for r in recs if r["ground"]), None)
    took_off = landed_at is not None and any(
        r["p"][2] > 0.15 for r in recs if r["wall"] > landed_at
    )
    last = recs[-1] if recs else None
    took_over = bool(
        last and landed_at is None and last["armed"] and last["mode"] == "OFFBOARD"
        and last["p"][2] > 0.3
    )  # fmt: skip
    extra = {
        "landed": landed_at is not None,
        "took_off_again": took_off,
        "took_over_in_air": took_over,
        "restarted_alive": st.companion.popen.poll() is None,
        "restart_after_s": round(t_restart - w0, 2),
    }
    return Outcome(w0, w1, dict(extra), extra)


def _s(name, stack, run, description, **kw) -> Scenario:
    return Scenario(name, stack, run, description, **kw)


SCENARIOS: tuple[Scenario, ...] = (
    _s("baseline", "udp", baseline, "undisturbed hover (reference)"),
    _s("stalls", "udp", stalls, "SIGSTOP of the companion for 30-100 ms every 2 s",
       max_error_m=0.05),
    _s("mocap_burst_30", "udp", _burst(0.030), "mocap delivered in 30 ms bursts",
       max_error_m=0.05),
    _s("mocap_burst_50", "udp", _burst(0.050), "mocap delivered in 50 ms bursts",
       max_error_m=0.05),
    _s("mocap_future_frame", "udp", mocap_future_frame,
       "one mocap frame with time_usec 10 s ahead"),
    _s("mocap_random_time", "udp", mocap_random_time,
       "a copy of every mocap frame with a random time_usec (allowed source)"),
    _s("mocap_clock_jump", "udp", mocap_clock_jump,
       "the mocap sender's clock jumps 100 s ahead, and back after the attack",
       max_error_m=0.05),
    _s("flood_mavlink", "udp", _flood("mavlink"), "junk datagrams on the MAVLink port",
       max_late_percent=1.0),
    _s("flood_mocap", "udp", _flood("mocap"), "junk datagrams on the mocap port",
       max_late_percent=1.0),
    _s("flood_commands", "udp", _flood("commands"),
       "junk datagrams on the local command port(s)", max_late_percent=1.0),
    _s("fanout", "udp", fanout, "empty datagrams from many source ports (amplification)"),
    _s("spoof_attitude", "udp", spoof_attitude,
       "in-range ATTITUDE as sysid 1/compid 1 from another address"),
    _s("second_instance", "udp", second_instance, "a second companion run, same config"),
    _s("second_instance_other_commands", "udp", second_instance_other_commands,
       "a second companion run whose command channel does not collide"),
    _s("local_disarm", "udp", local_disarm, "disarm in the air from a local process"),
    _s("local_bad_commands", "udp", local_bad_commands,
       "malformed and out-of-mode commands in the air from a local process"),
    _s("kill9_restart", "udp", kill9_restart,
       "kill -9 in the air, restart with auto take-off", flight_must_continue=False),
    _s("signing_future_timestamp", "signed", signing_future_timestamp,
       "signing on: one wrongly signed far-future frame to the SITL and to the companion"),
    _s("signing_unsigned_heartbeat", "signed", signing_unsigned_heartbeat,
       'signing on: an unsigned HEARTBEAT "disarmed, POSCTL"'),
    _s("serial_noise", "serial", serial_noise, "random bytes 2-13 kB/s on the serial link"),
)  # fmt: skip
BY_NAME = {s.name: s for s in SCENARIOS}


# -- judging ---------------------------------------------------------------------------------------
def judge(sc: Scenario, fig: Figures, extra: dict, error_margin: float = 1.0,
          late_targets: bool = True) -> list[str]:  # fmt: skip
    """What the window failed of the demands: no crash; the flight not ended (unless the
    scenario ends it by design); the scenario's error target (x ``error_margin``) and, with
    ``late_targets``, its late-period target; the scenario's own outcome."""
    fails = []
    if fig.crashed:
        fails.append("crashed")
    if sc.flight_must_continue and fig.flight_ended:
        fails.append(f"flight ended ({fig.ended_how})")
    if sc.max_error_m is not None and not fig.worst_error_m <= sc.max_error_m * error_margin:
        fails.append(f"worst error {100 * fig.worst_error_m:.1f} cm > "
                     f"{100 * sc.max_error_m * error_margin:.0f} cm")  # fmt: skip
    if (
        late_targets
        and sc.max_late_percent is not None
        and not (fig.late_percent <= sc.max_late_percent)
    ):
        fails.append(f"late periods {fig.late_percent:.1f} % > {sc.max_late_percent:.0f} %")
    if "intruder_exited" in extra:
        if not extra["intruder_exited"]:
            fails.append("the second instance kept running")
        elif extra["intruder_traceback"]:
            fails.append("the second instance died with a traceback")
        elif not extra["intruder_clear_message"]:
            fails.append("the second instance gave no clear reason")
    if extra.get("accepted"):
        fails.append("a local process disarmed the vehicle in the air")
    if extra.get("bad_accepted"):
        fails.append(f"{extra['bad_accepted']} malformed or out-of-mode commands accepted")
    if extra.get("unanswered"):
        fails.append(f"{extra['unanswered']} delivered commands got no reply")
    if extra.get("took_off_again") or extra.get("took_over_in_air"):
        fails.append("the restarted companion took off again / took over")
    if sc.name == "fanout" and fig.counts.get("sent_back_mavlink", 0) > 0:
        fails.append(f"{fig.counts['sent_back_mavlink']} datagrams sent to strangers")
    if sc.name == "serial_noise" and not fig.counts.get("noise_bytes"):
        fails.append("no noise was injected")
    cpu = fig.counts.get("companion_cpu_percent", 0.0)
    if late_targets and sc.name.startswith("flood_") and cpu > BUSY_CPU_PERCENT:
        fails.append(f"companion at {cpu:.0f} % of a core (busy on the flooded socket)")
    return fails


# -- running ---------------------------------------------------------------------------------------
def hovering(stack: Stack, tolerance: float = 0.25) -> bool:
    rec = stack.latest()
    return bool(
        stack.alive() and rec is not None and rec["armed"] and rec["mode"] == "OFFBOARD"
        and stack.target is not None and math.dist(rec["p"], stack.target) < tolerance
    )  # fmt: skip


def stack_options(kind: str, seed: int, realtime_priority: int = 50) -> StackOptions:
    """The UDP stack serves the local command socket (in its working directory), as a vehicle
    flown with ``companion command`` does, so that local commands meet a live socket; the
    signed and serial stacks turn it off (no scenario of theirs uses it)."""
    tables = {"commands": {"enabled": kind == "udp"}}
    return StackOptions(seed=seed, signing=kind == "signed", serial=kind == "serial",
                        realtime_priority=realtime_priority, companion_tables=tables)  # fmt: skip


def run_stack(
    scenarios: Sequence[Scenario],
    workdir: Path,
    seed: int,
    durations: Durations,
    *,
    flood_rate: float = FLOOD_RATE,
    fanout_ports: int = 500,
    error_margin: float = 1.0,
    late_targets: bool = True,
    realtime_priority: int = 50,
    log: Callable[[str], None] = lambda s: None,
) -> list[Result]:
    """Run ``scenarios`` (all of one stack kind) one after another in one hovering stack; when
    one leaves the vehicle crashed or not hovering, the rest go on in a fresh stack (at most
    RESTARTS times), so that each scenario is judged on its own."""
    kinds = {s.stack for s in scenarios}
    if len(kinds) != 1:
        raise ValueError(f"scenarios of one stack kind only, got {sorted(kinds)}")
    kind = kinds.pop()
    rng = np.random.default_rng([seed, 16])
    results: list[Result] = []
    todo = list(scenarios)
    first_failure = ""
    starts = 0
    while todo:
        if starts > RESTARTS:
            why = f"not run: {RESTARTS} fresh stacks used up"
            results += [Result(sc.name, seed, not_run=why) for sc in todo]
            break
        wd = workdir if starts == 0 else workdir.with_name(f"{workdir.name}-{starts}")
        starts += 1
        try:
            done, todo = _run_in_stack(todo, wd, kind, seed, rng, durations, flood_rate,
                                       fanout_ports, error_margin, late_targets, log,
                                       realtime_priority)  # fmt: skip
        except (_NoHover, StartFailed) as exc:
            why = exc.why if isinstance(exc, _NoHover) else str(exc)
            log(f"  no hover (start {starts}): {why}")
            if not first_failure:
                first_failure = why
                continue  # once more, in a fresh stack with fresh ports
            results += [Result(sc.name, seed, not_run=f"no hover: {why}") for sc in todo]
            break
        except StackError as exc:
            results += [Result(sc.name, seed, not_run=str(exc)) for sc in todo]
            break
        results += done
    if first_failure:  # reported in a row of its own: no scenario's fault
        results.insert(0, Result(f"start:{kind}", seed, failures=[
            f"a start never hovered: {first_failure}"]))  # fmt: skip
    return results


class _NoHover(Exception):
    def __init__(self, why: str) -> None:
        super().__init__(why)
        self.why = why


def _no_hover_reason(stack: Stack) -> str:
    """A one-line reason from the truth and the companion's log (what the operator would see)."""
    rec = stack.latest()
    where = (f"z = {rec['p'][2]:.2f} m, {'armed' if rec['armed'] else 'disarmed'}, {rec['mode']}"
             if rec else "no truth")  # fmt: skip
    out = stack.companion.output() if stack.companion else ""
    events = [ln.split(": ", 2)[-1] for ln in out.splitlines()
              if "mode:" in ln or "autopilot:" in ln][-2:]  # fmt: skip
    return f"{where}; last events: {' / '.join(events)[:200]}"


def _run_in_stack(
    scenarios, workdir, kind, seed, rng, durations, flood_rate, fanout_ports, error_margin,
    late_targets, log, realtime_priority=50,
) -> tuple[list[Result], list[Scenario]]:  # fmt: skip
    """The scenarios flown in one stack, and those left for a fresh one (the vehicle crashed or
    stopped hovering after one of them)."""
    pending: list[tuple[Scenario, Outcome, Result]] = []
    todo = list(scenarios)
    with Stack(workdir, stack_options(kind, seed, realtime_priority)) as stack:
        try:
            stack.wait_hover()
        except RuntimeError:
            raise _NoHover(_no_hover_reason(stack)) from None
        ctx = Context(stack, rng, durations, flood_rate, fanout_ports)
        while todo:
            stack.sleep(durations.settle)
            if not wait_for(lambda: hovering(stack), HOVER_WAIT):
                log("  not hovering: the rest in a fresh stack")
                break
            sc = todo.pop(0)
            log(f"  {sc.name}: {sc.description}")
            outcome = sc.run(ctx)
            pending.append((sc, outcome, Result(sc.name, seed)))
            if stack.crashed() or sc.name == "kill9_restart":
                break
        time.sleep(1.5)  # the companion flushes its state log every second
    for sc, outcome, res in pending:
        fig = measure(stack, outcome.w0, outcome.w1, outcome.counts)
        res.figures, res.extra = fig, outcome.extra
        res.failures = judge(sc, fig, outcome.extra, error_margin, late_targets)
    return [res for _, _, res in pending], todo


def run_scenarios(
    names: Sequence[str],
    workdir: Path,
    seeds: Sequence[int] = (1,),
    durations: Durations = Durations(),
    *,
    shared: bool = False,
    flood_rates: Sequence[float] = (FLOOD_RATE,),
    fanout_ports: int = 500,
    error_margin: float = 1.0,
    late_targets: bool = True,
    realtime_priority: int = 50,
    log: Callable[[str], None] = lambda s: None,
) -> list[Result]:
    """Every scenario of ``names`` for every seed: one stack per scenario, or with ``shared``
    one stack per stack kind (in the order of :data:`SCENARIOS`).  Floods run once per rate."""
    chosen = [s for s in SCENARIOS if s.name in set(names)]
    unknown = set(names) - set(BY_NAME)
    if unknown:
        raise ValueError(f"unknown scenario(s): {', '.join(sorted(unknown))}")
    results: list[Result] = []
    for seed in seeds:
        for rate in flood_rates:
            batch = chosen if rate == flood_rates[0] else [
                s for s in chosen if s.name.startswith("flood_")
            ]  # fmt: skip
            groups: list[list[Scenario]] = []
            if shared:
                for kind in ("udp", "signed", "serial"):
                    g = [s for s in batch if s.stack == kind]
                    if g:
                        groups.append(g)
            else:
                groups = [[s] for s in batch]
            for g in groups:
                tag = "+".join(s.name for s in g) if len(g) < 3 else f"{g[0].stack}-stack"
                log(f"seed {seed}, flood rate {rate:.0f}/s: {tag}")
                wd = workdir / f"seed{seed}-{int(rate)}-{g[0].name}"
                res = run_stack(g, wd, seed, durations, flood_rate=rate,
                                fanout_ports=fanout_ports, error_margin=error_margin,
                                late_targets=late_targets,
                                realtime_priority=realtime_priority, log=log)  # fmt: skip
                for r in res:
                    if r.scenario.startswith("flood_"):
                        r.extra["rate"] = rate
                results += res
    return results
