"""The paper's hover experiment in simulation (`sitl paper`), and what the issue asserts of it."""

import json
import math

import pytest

from companion.core.config import PAPER_ESTIMATE
from sitl.cli import main as sitl_main
from sitl.plant.vehicle import load_vehicle


@pytest.fixture
def flight(paper_flight):
    return paper_flight


def test_companion_default_estimate_is_the_paper_preset_estimate():
    assert load_vehicle("paper").estimate == PAPER_ESTIMATE


def test_the_experiment_flies_the_papers_gains_in_process_and_over_mavlink(flight, tmp_path):
    """The paper's Lambda on its vehicle, not the (faster) defaults, on both paths."""
    from companion.core.adaptive import LamScale
    from companion.core.config import PAPER_LAM, FlightConfig
    from companion.io.files import load_toml
    from companion.service.config import service_config_from_mapping
    from lab.experiment import service_toml

    gains = flight.result.core.controller.gains
    assert gains.lam == PAPER_LAM != FlightConfig().control.gains.lam
    assert gains.lam_scale is LamScale.NOMINAL is not FlightConfig().control.gains.lam_scale
    ports = {"offboard_target": 14540, "mocap": 14600}
    path = tmp_path / "companion.toml"
    path.write_text(service_toml(ports, tmp_path / "logs", lockstep=True, duration=75.0, t_on=23.0))
    cfg = service_config_from_mapping(dict(load_toml(path)))
    assert cfg.control.gains.lam == PAPER_LAM
    assert cfg.control.gains.lam_scale is LamScale.NOMINAL
    # eq. (6)'s own command on both paths, whatever the default of the torque-bias estimate
    assert not cfg.control.robustness.torque_bias
    assert not flight.result.core.controller.robust.torque_bias


def test_before_activation_errors_are_biased_as_in_the_paper(flight):
    before = flight.summary["before"]
    # the thrust coefficient is overestimated: the vehicle hovers well below z_d = 0.8 m
    assert before["z_abs_mean_m"] > 0.1
    sel = [r for r in flight.result.records if 3.0 <= r["t"] < 23.0]
    mean_e = [sum(r["e"][i] for r in sel) / len(sel) for i in range(4)]
    assert mean_e[0] < -0.1
    # attitude errors "almost always either positive or negative", yaw most of all (Fig. 7)
    for i in (1, 2, 3):
        same_sign = sum(1 for r in sel if r["e"][i] * mean_e[i] > 0) / len(sel)
        assert same_sign > 0.9, f"axis {i}"
    assert abs(mean_e[3]) > abs(mean_e[1]) and abs(mean_e[3]) > math.radians(3)


def test_after_activation_the_errors_converge(flight):
    after, before = flight.summary["after"], flight.summary["before"]
    assert after["z_abs_mean_m"] < 0.02
    for axis in ("phi", "theta", "psi"):
        assert after[f"{axis}_rms_rad"] < math.radians(1.0), axis
    assert before["v_mean"] >= 10 * after["v_mean"]
    assert not flight.summary["crashed"]


def test_adaptation_switched_on_at_23_s(flight):
    assert flight.summary["t_on"] == pytest.approx(23.0, abs=0.021)
    assert flight.summary["before"]["t1"] == pytest.approx(23.0, abs=0.021)
    assert flight.summary["after"]["t1"] == pytest.approx(75.0, abs=0.021)


def test_sitl_paper_command_writes_json_table_and_figures(tmp_path, capsys):
    out = tmp_path / "figs"
    summary = tmp_path / "paper.json"
    rc = sitl_main(["paper", "--seeds", "1", "2", "--duration", "30", "--t-on", "15",
                    "--out", str(out), "--json", str(summary)])  # fmt: skip
    assert rc == 0
    data = json.loads(summary.read_text())
    assert [f["seed"] for f in data["flights"]] == [1, 2]
    keys = {"z_abs_mean_m", "phi_rms_rad", "theta_rms_rad", "psi_rms_rad", "v_mean"}
    for f in data["flights"]:
        assert keys <= set(f["before"]) and keys <= set(f["after"])
        assert f["after"]["v_mean"] < f["before"]["v_mean"]
    # different seeds are different flights (sensor noise), not copies
    assert data["flights"][0]["after"] != data["flights"][1]["after"]
    for name in ("fig6_states.png", "fig7_errors.png", "fig8_lyapunov.png"):
        png = (out / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    table = capsys.readouterr().out
    assert "before" in table and "after" in table and "seed 2" in table


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--t-on", "-5"], "--t-on"),
        (["--t-on", "100", "--duration", "10"], "--t-on"),
        (["--duration", "nan"], "--duration"),
        (["--duration", "-1"], "--duration"),
        (["--out", "/etc/passwd"], "--out"),
    ],
)
def test_the_experiments_refuse_a_schedule_they_cannot_report_before_flying(argv, flag, capsys):
    """``companion experiment`` and ``sitl paper``: one line naming the flag, exit 2, and no
    process started (the check comes before any flight)."""
    from companion.cli import main as companion_main

    for main, cmd in ((companion_main, "experiment"), (sitl_main, "paper")):
        assert main([cmd, *argv, "--no-figures"] if flag != "--out" or cmd == "experiment"
                    else [cmd, *argv]) == 2  # fmt: skip
        err = capsys.readouterr().err
        assert flag in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
