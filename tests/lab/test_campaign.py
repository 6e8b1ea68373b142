"""Campaign machinery on small campaigns; plant events; the figure-8 trajectory."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.config import FlightConfig
from companion.core.errors import ConfigError
from companion.core.flight import MOVING_HOLD, FlightCore
from companion.core.measurements import AttitudeSample, PositionSample
from lab.campaign import aggregate, check_targets, fly_flight, format_markdown, run_campaign
from lab.scenarios import (
    CONTROLLERS,
    HOVER_VARIANTS,
    FigureEight,
    PlantEvent,
    ScenarioSpec,
    VehicleSpec,
)
from sitl.plant.dynamics import Multirotor
from sitl.plant.vehicle import load_vehicle, random_vehicle
from sitl.simulate import Action, Scenario, fly


def _short(name: str = "short", **kw) -> ScenarioSpec:
    base = dict(
        name=name,
        description="test",
        flights=((VehicleSpec("paper"), 1),),
        duration=25.0,
        t_on=0.5,
        window=(18.0, 25.0),
        settle_from=0.5,
    )
    base.update(kw)
    return ScenarioSpec(**base)


def _fd_jacobian(plant: Multirotor) -> np.ndarray:
    wmax = plant.params.omega_max
    u0 = [(o / wmax) ** 2 for o in plant.motor_speeds]
    cols = []
    for i in range(plant.n_rotors):
        up, um = list(u0), list(u0)
        up[i] += 1e-4
        um[i] -= 1e-4
        ap = plant.accelerations([wmax * math.sqrt(x) for x in up])
        am = plant.accelerations([wmax * math.sqrt(x) for x in um])
        cols.append([(p - m) / 2e-4 for p, m in zip(ap, am, strict=True)])
    return np.array(cols).T


# -- plant events --------------------------------------------------------------------------


def test_payload_changes_mass_cm_inertia_and_keeps_the_frame_in_place() -> None:
    v = load_vehicle("paper")
    plant = Multirotor(v)
    plant.hover(1.0)
    plant.set_state(rates=(0.1, -0.2, 0.05), euler=(0.1, -0.05, 0.3))
    frame0 = plant.frame_position()
    a_before = v.true_matrix()
    offset = (0.05, 0.03, -0.06)
    mp = 0.3 * v.mass
    plant.add_payload(mp, offset)
    p = plant.params
    assert p.mass == pytest.approx(1.3 * v.mass)
    cm = (v.mass * np.array(v.cm_offset) + mp * np.array(offset)) / p.mass
    assert np.allclose(p.cm_offset, cm)
    d = np.array(offset) - cm
    d0 = np.array(v.cm_offset) - cm
    par = lambda r: r @ r * np.eye(3) - np.outer(r, r)  # noqa: E731
    assert np.allclose(p.inertia_matrix(), v.inertia_matrix() + v.mass * par(d0) + mp * par(d))
    assert np.allclose(plant.frame_position(), frame0, atol=1e-12)  # the body did not jump
    assert not np.allclose(p.true_matrix(), a_before, rtol=0.05)
    plant.set_state(euler=(0.0, 0.0, 0.3), rates=(0.0, 0.0, 0.0))  # eq. (5) is about level hover
    assert np.allclose(_fd_jacobian(plant), p.true_matrix(), rtol=1e-3, atol=1e-3)


def test_motor_degradation_scales_one_rotor_and_matches_the_jacobian() -> None:
    v = load_vehicle("quad")
    plant = Multirotor(v)
    plant.hover(1.0)
    az0 = plant.accelerations()[0]
    plant.set_rotor_thrust_scale(1, 0.7)
    assert plant.params.k[1] == pytest.approx(0.7 * v.k[1])
    assert plant.params.b[1] == pytest.approx(0.7 * v.b[1])
    assert plant.params.k[0] == v.k[0]
    assert plant.accelerations()[0] == pytest.approx(az0 * (1 - 0.3 / 4), rel=1e-6)
    assert np.allclose(_fd_jacobian(plant), plant.params.true_matrix(), rtol=1e-3, atol=1e-3)
    plant.set_rotor_thrust_scale(1, 1.0)  # relative to the original, not cumulative
    assert plant.params.k[1] == pytest.approx(v.k[1])
    with pytest.raises(ValueError):
        plant.set_rotor_thrust_scale(9, 0.5)
    with pytest.raises(ValueError):
        plant.set_rotor_thrust_scale(0, 0.0)


def test_scenario_plant_actions_really_change_the_flown_plant() -> None:
    v = load_vehicle("paper")
    spec = _short(events=(PlantEvent(5.0, "payload"), PlantEvent(6.0, "motor", rotor=2)))
    res = fly(v, spec.scenario("adaptive"), seed=1, record_every=0)
    assert res.plant.params.mass == pytest.approx(1.3 * v.mass)
    assert res.plant.params.k[2] == pytest.approx(0.7 * v.k[2])
    assert not res.crashed


# -- trajectory ----------------------------------------------------------------------------


def test_figure_eight_starts_and_ends_at_rest_with_consistent_feed_forward() -> None:
    f = FigureEight()
    for tau in (0.0, f.duration):
        p, v, a = f.sample(tau)
        assert np.allclose(p, 0.0, atol=1e-9) and np.allclose(v, 0.0, atol=1e-9)
        assert np.allclose(a, 0.0, atol=1e-9)
    h = 1e-5
    for tau in np.linspace(0.5, f.duration - 0.5, 17):
        p1, v1, _ = f.sample(tau - h)
        p2, v2, _ = f.sample(tau + h)
        _, v, a = f.sample(tau)
        assert np.allclose((np.array(p2) - p1) / (2 * h), v, atol=1e-5)
        assert np.allclose((np.array(v2) - v1) / (2 * h), a, atol=1e-4)
    xs = [f.sample(t)[0][0] for t in np.linspace(0, f.duration, 600)]
    assert max(xs) == pytest.approx(f.a, rel=0.01)


def test_follow_is_refused_unless_holding_and_tracks_in_flight() -> None:
    core = FlightCore()
    core.on_attitude(AttitudeSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    core.on_position(PositionSample(0.0, 0.0, 0.0, 0.0))
    assert not core.follow(0.0, FigureEight())  # idle: refused, with an event
    assert core.events[-1].kind == "refused"
    v = load_vehicle("quad")
    scen = Scenario(
        45.0,
        (
            Action(0.5, "takeoff"),
            Action(0.5, "adaptation", True),
            Action(10.0, "trajectory", FigureEight(duration=30.0)),
        ),
    )
    moving = []
    res = fly(v, scen, seed=2, observer=lambda out, core, plant: moving.append(
        (out.t, core.controller.reference_moving)))  # fmt: skip
    # the gain schedule is off while the reference moves, and MOVING_HOLD s after
    assert not any(m for t, m in moving if 3.0 < t < 10.0)  # hover (the climb is vertical)
    assert all(m for t, m in moving if 10.5 < t < 39.9)  # it starts from rest
    assert not any(m for t, m in moving if t > 40.0 + MOVING_HOLD + 0.05)
    rec = [r for r in res.records if 12.0 <= r["t"] <= 38.0]
    pd = np.array([r["position_d"] for r in rec])
    pos = np.array([r["position"] for r in rec])
    assert pd[:, 0].max() > 0.7 and pd[:, 1].min() < -0.3  # the reference flew the figure-8
    assert np.sqrt(np.mean(np.sum((pos - pd) ** 2, axis=1))) < 0.15
    assert any(e["detail"] == "complete" for e in res.events if e["event"] == "trajectory")
    assert np.allclose(res.records[-1]["position_d"][:2], 0.0, atol=0.01)  # holds the end point


# -- campaign machinery ---------------------------------------------------------------------


def test_oracle_beats_nominal_on_a_mismatched_vehicle() -> None:
    spec = _short()
    oracle = fly_flight(spec, 0, "oracle")
    nominal = fly_flight(spec, 0, "nominal")
    assert not oracle["diverged"] and not nominal["diverged"]
    assert oracle["rms_z_m"] < 0.1 * nominal["rms_z_m"]
    assert oracle["rms_att_rad"] < 0.5 * nominal["rms_att_rad"]
    assert math.isinf(nominal["settle_s"]) and oracle["settle_s"] < 3.0


def test_a_vehicle_that_cannot_hover_fails_for_every_controller(tmp_path) -> None:
    res = run_campaign(
        quick=True,
        scenarios=["underpowered"],
        workers=1,
        out_dir=tmp_path,
        json_path=tmp_path / "c.json",
        plots=False,
        progress=False,
    )
    hover = {c for c, _ in HOVER_VARIANTS}  # every inner law
    assert hover == set(CONTROLLERS)
    assert {r["controller"] for r in res.rows} == hover
    assert all(r["diverged"] and r["reason"] == "grounded" for r in res.rows)
    doc = json.loads((tmp_path / "c.json").read_text())
    results = doc["results"]
    assert {r["controller"] for r in results} == hover
    for r in results:
        assert r["scenario"] == "underpowered" and r["flights"] == 1 and r["diverged"] == 1
        for key in ("rms_z_m", "rms_att_rad", "max_att_rad", "settle_s"):
            assert key in r
    table = (tmp_path / "campaign.md").read_text()
    assert table.count("grounded 1") == len(CONTROLLERS)
    assert (tmp_path / "campaign.csv").read_text().count("grounded") == len(CONTROLLERS)


def test_fixed_seed_gives_identical_results_and_another_seed_does_not() -> None:
    spec = _short(duration=12.0, window=(8.0, 12.0))
    a = fly_flight(spec, 0, "adaptive")
    b = fly_flight(spec, 0, "adaptive")
    other = fly_flight(replace(spec, flights=((VehicleSpec("paper"), 2),)), 0, "adaptive")
    strip = lambda r: json.dumps({k: v for k, v in r.items() if k != "wall_s"})  # noqa: E731
    assert strip(a) == strip(b)  # (NaN-aware: settle_s is NaN for a trajectory)
    assert strip(a) != strip(other)


def test_targets_flag_an_adaptive_divergence_where_a_baseline_holds() -> None:
    def row(ctl: str, diverged: bool) -> dict:
        return {
            "scenario": "s",
            "controller": ctl,
            "vehicle": "v",
            "seed": 1,
            "diverged": diverged,
            "reason": "tilt" if diverged else "none",
            "settle_s": 1.0,
            **{k: 0.01 for k in ("rms_z_m", "max_z_m", "rms_att_rad", "max_att_rad")},
            **{k: 0.01 for k in ("rms_pos_m", "max_pos_m", "effort", "activity")},
            "saturated_frac": 0.0,
        }

    rows = [row("adaptive", True), row("nominal", True), row("pid", False)]
    summary = aggregate(rows)
    targets = check_targets(rows, summary)
    assert targets[0][0].startswith("adaptive never diverges") and not targets[0][1]
    assert "tilt 1" in format_markdown(summary, targets)
    rows[2]["diverged"] = True
    assert check_targets(rows, aggregate(rows))[0][1]


def test_random_vehicle_spec_is_the_seeded_random_vehicle() -> None:
    assert VehicleSpec(random_seed=5, n_rotors=6).build() == random_vehicle(5, 6)
    weak = VehicleSpec("quad", thrust_to_weight=0.9).build()
    assert weak.thrust_to_weight() == pytest.approx(0.9)
    assert weak.estimate == load_vehicle("quad").estimate  # the user still believes the data sheet


def test_flight_config_of_a_scenario_is_the_vehicles_estimate() -> None:
    v = random_vehicle(3, 4)
    cfg = _short().flight_config(v)
    assert isinstance(cfg, FlightConfig) and cfg.estimate == v.estimate
    assert cfg.mission.airborne_altitude == pytest.approx(0.03)


# -- trajectory rows ------------------------------------------------------------------------


def test_trajectory_rows_fly_both_outer_loops_with_rotor_drag_and_wind():
    from lab.scenarios import TRAJECTORY_VARIANTS, campaign_scenarios

    quick = {s.name: s for s in campaign_scenarios(quick=True)}
    full = {s.name: s for s in campaign_scenarios()}
    rows = ("figure8_drag", "figure8_wind", "figure8_fast", "figure8_payload", "circle_drag",
            "circle_wind", "waypoints_drag")  # fmt: skip
    for name in rows:
        assert quick[name].variants == full[name].variants == TRAJECTORY_VARIANTS
        assert quick[name].aero is not None and quick[name].aero.rotor_drag
        assert len(full[name].flights) == 5 and len(quick[name].flights) == 1
        traj = full[name].trajectory[1]
        assert full[name].window == (full[name].trajectory[0],
                                     full[name].trajectory[0] + traj.duration)  # fmt: skip
    assert quick["figure8_wind"].aero.wind is not None and quick["figure8_drag"].aero.wind is None
    assert any(e.kind == "payload" for e in quick["figure8_payload"].events)
    # every controller meets the same gusts; another flight's seed gives other gusts
    spec = quick["figure8_wind"]
    assert spec.plant_aero(1) == spec.plant_aero(1) and spec.plant_aero(1) != spec.plant_aero(2)
    # the hover and fault rows fly the paper's PD; the paper's hover also the tracking loop
    assert {o for _, o in quick["random_hover_4"].variants} == {"paper"}
    assert {o for _, o in quick["payload"].variants} == {"paper"}
    assert ("adaptive", "tracking") in quick["paper_hover"].variants


def test_the_outer_loop_of_a_flight_is_the_rows_own():
    spec = _short(duration=14.0, window=(8.0, 14.0), settle_from=None,
                  trajectory=(8.0, FigureEight(duration=6.0, laps=1, ramp=1.5)))  # fmt: skip
    paper = fly_flight(spec, 0, "adaptive")
    tracked = fly_flight(spec, 0, "adaptive", outer="tracking")
    assert paper["outer"] == "paper" and tracked["outer"] == "tracking"
    assert tracked["rms_pos_m"] < paper["rms_pos_m"]
    with pytest.raises(ValueError, match="outer loop"):
        spec.flight_config(load_vehicle("paper"), "geometric")


def test_trajectory_targets_compare_with_the_pid_behind_the_same_outer_loop():
    def row(scen, ctl, outer, rms):
        return {
            "scenario": scen, "controller": ctl, "outer": outer, "vehicle": "v", "seed": 1,
            "diverged": False, "reason": "none", "settle_s": math.nan,
            **{k: 0.01 for k in ("rms_z_m", "max_z_m", "rms_att_rad", "max_att_rad")},
            "rms_pos_m": rms, "max_pos_m": 2 * rms, "effort": 1.0, "activity": 0.0,
            "saturated_frac": 0.0,
        }  # fmt: skip

    rows = [
        row("figure8_drag", "adaptive", "tracking", 0.02),
        row("figure8_drag", "pid", "tracking", 0.03),
        row("figure8_drag", "adaptive", "paper", 0.08),
        row("figure8_drag", "pid", "paper", 0.07),
        row("figure8_wind", "adaptive", "tracking", 0.045),
        row("figure8_wind", "pid", "tracking", 0.05),
    ]
    targets = {name: ok for name, ok, _ in check_targets(rows, aggregate(rows))}
    assert targets["figure8_drag: adaptive+tracking rms position error <= 2.5 cm"]
    assert not targets["figure8_wind: adaptive+tracking rms position error <= 4 cm"]
    assert targets["figure8_drag (tracking loop): adaptive rms position error <= pid"]
    assert not targets["figure8_drag (paper loop): adaptive rms position error <= pid"]
    table = format_markdown(aggregate(rows))
    assert "| figure8_drag | adaptive | tracking | 1 | 0 |" in table


def test_tracking_overrides_reach_every_flight_and_bad_ones_name_the_key(capsys):
    from lab.campaign import _specs
    from sitl.cli import main as sitl_main

    specs = _specs(True, None, {"observer": False, "disturbance_estimate": False, "kp": 1.2})
    for spec in specs:
        t = spec.flight_config(load_vehicle("paper"), "tracking").control.tracking
        assert t.enabled and not t.observer and t.kp == 1.2
    assert sitl_main(["campaign", "--quick", "--tracking", "observer=1"]) == 2
    assert "--tracking observer: must be true or false" in capsys.readouterr().err
    assert sitl_main(["campaign", "--quick", "--tracking", "kp=soft"]) == 2
    assert sitl_main(["campaign", "--quick", "--tracking", "enabled=false"]) == 2
    assert sitl_main(["campaign", "--quick", "--tracking", "observer=false"]) == 2  # needs it
    assert "disturbance_estimate" in capsys.readouterr().err


def test_a_lam_override_reaches_every_flight_and_a_bad_one_names_the_key(capsys):
    from lab.campaign import _specs
    from sitl.cli import main as sitl_main

    lam = (4.3, 10.0, 10.0, 1.0)
    for spec in _specs(True, None, None, lam=lam):
        assert spec.flight_config(load_vehicle("paper")).control.gains.lam == lam
    assert FlightConfig().control.gains.lam != lam  # the defaults are left alone
    assert sitl_main(["campaign", "--quick", "--lam", "4.3", "10", "-1", "1"]) == 2
    assert "--lam.lam[2]: must be a finite number > 0" in capsys.readouterr().err
    assert sitl_main(["campaign", "--quick", "--lam", "300", "20", "20", "2"]) == 2
    assert "--lam.lam[0]: 300 x schedule_max 1.25 exceeds K^2" in capsys.readouterr().err
    off = {"gain_schedule": False}  # lam 6 <= K^2 = 6.25 with the schedule off
    assert _specs(True, None, None, lam=(6.0, 20.0, 20.0, 2.0), robustness=off)
    with pytest.raises(ConfigError, match=r"^--lam\.lam\[0\]"):
        _specs(True, None, None, lam=(6.0, 20.0, 20.0, 2.0))


def test_robustness_overrides_reach_every_flight_and_bad_ones_name_the_key(capsys):
    from lab.campaign import _specs
    from sitl.cli import main as sitl_main

    over = {"torque_bias": True, "bias_gain": (0.0, 12.0, 12.0, 3.0)}
    for spec in _specs(True, None, None, robustness=over):
        r = spec.flight_config(load_vehicle("paper")).control.robustness
        assert r.torque_bias and r.bias_gain == (0.0, 12.0, 12.0, 3.0)
    assert not FlightConfig().control.robustness.torque_bias  # the defaults are left alone
    assert sitl_main(["campaign", "--quick", "--robustness", "torque_bias=yes"]) == 2
    assert "--robustness torque_bias: must be true or false" in capsys.readouterr().err
    assert sitl_main(["campaign", "--quick", "--robustness", "bias_gain=0,a,1,1"]) == 2
    assert "comma-separated numbers" in capsys.readouterr().err
    bad = ["campaign", "--quick", "--robustness", "torque_bias=true", "bias_gain=0,30,10,2"]
    assert sitl_main(bad) == 2
    assert "--robustness.bias_gain[1]" in capsys.readouterr().err


def test_bad_campaign_selections_name_the_flag_and_what_is_known(capsys):
    from sitl.cli import main as sitl_main

    assert sitl_main(["campaign", "--quick", "--scenarios", "figure8", "hover"]) == 2
    err = capsys.readouterr().err
    assert "--scenarios: unknown ['hover']; known: [" in err and "'figure8'" in err
    assert "Traceback" not in err
    assert sitl_main(["campaign", "--quick", "--workers", "0"]) == 2
    assert "--workers: must be at least 1, got 0" in capsys.readouterr().err
    assert sitl_main(["campaign", "--quick", "--random-count", "0"]) == 2
    assert "--random-count: must be at least 1, got 0" in capsys.readouterr().err
