"""The service configuration: every class of error names the key and what is allowed.

Each case goes through the file path a user takes (:func:`check_config`, what
``companion check-config FILE`` prints) and through :func:`load_service_config`.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from companion.core.errors import ConfigError
from companion.service.config import ServiceConfig, load_service_config
from companion.service.config_check import check_config

ROOT = Path(__file__).resolve().parents[2]
_PAPER_POSITIONS = "[[0.127, -0.127], [-0.127, 0.127], [0.127, 0.127], [-0.127, -0.127]]"


def estimate(**override: str) -> str:
    """A whole [estimate] table (all its keys are required) with some values replaced."""
    values = {
        "positions": _PAPER_POSITIONS,
        "spins": "['cw', 'cw', 'ccw', 'ccw']",
        "mass": "1.07",
        "gamma": "2.0",
        "k": "1.25e-5",
        "b": "2.0e-7",
        "omega_max": "820.0",
        **override,
    }
    return "[estimate]\n" + "".join(f"{k} = {v}\n" for k, v in values.items())


CASES = {
    "unknown key": ("[link]\nurll = 'x'\n", "link.urll", "unknown key; allowed keys here"),
    "unknown table": ("[linc]\nurl = 'x'\n", "linc", "unknown key"),
    "wrong type": ("[control]\nrate_hz = 'fast'\n", "control.rate_hz", "must be a number"),
    "wrong type (bool)": ("[model]\nload_on_start = 1\n", "model.load_on_start", "true or false"),
    "wrong type (table)": ("control = 5\n", "control", "must be a table"),
    "wrong array length": ("[control.gains]\nk = [1.0, 2.0]\n", "control.gains.k", "4 elements"),
    "out of range": ("[control]\nrate_hz = 5000.0\n", "control.rate_hz", "[1, 1000] Hz"),
    "out of range (baud)": ("[link]\nbaud = 12345\n", "link.baud", "unsupported baud"),
    "out of range (port)": ("[mocap]\nlisten = '127.0.0.1:0'\n", "mocap.listen", "1..65535"),
    "not a choice": ("[link]\nclock = 'sundial'\n", "link.clock", "must be one of"),
    "NaN": (estimate(mass="nan"), "estimate.mass", "must be finite"),
    "missing required key": ("[estimate]\nmass = 1.0\n", "estimate.positions", "is required"),
    "infinity": ("[mission]\nmax_altitude = inf\n", "mission.max_altitude", "must be finite"),
    "negative": ("[failsafe]\nmocap_timeout = -1.0\n", "failsafe.mocap_timeout", "must be > 0"),
    "bad rotor layout (3 rotors)": (
        estimate(positions="[[0.1, 0.0], [-0.1, 0.1], [-0.1, -0.1]]", spins="['cw', 'ccw', 'cw']"),
        "estimate.positions",
        "at least 4 rotors",
    ),
    "bad rotor layout (collinear)": (
        estimate(positions="[[0.1, 0.0], [0.2, 0.0], [-0.1, 0.0], [-0.2, 0.0]]"),
        "estimate.positions",
        "collinear",
    ),
    "bad rotor layout (spins)": (
        estimate(spins="['cw', 'cw', 'cw', 'cw']"),
        "estimate.spins",
        "both cw and ccw",
    ),
    "bad rotor layout (spin count)": (
        estimate(spins="['cw', 'ccw']"),
        "estimate.spins",
        "2 entries for 4 rotors",
    ),
    "torque-bias gain above the bound": (
        "[control.robustness]\ntorque_bias = true\nbias_gain = [0.0, 10.0, 10.0, 8.0]\n",
        "control.robustness.bias_gain[3]",
        "0.6 K^2",
    ),
    "lateral gains above attitude gains": (
        "[control.lateral]\nkp = 9.0\n",
        "control.lateral.kp",
        "must be below the attitude gains",
    ),
    "lateral kd above attitude gains": (
        "[control.gains]\nk = [2.5, 8.0, 8.0, 1.0]\nlam = [3.0, 20.0, 20.0, 0.5]\n",
        "control.lateral.kp",
        "smallest 1.0",
    ),
    "logging sizes": (
        "[logging]\nmax_file_mb = 50.0\nmax_total_mb = 10.0\n",
        "logging.max_total_mb",
        "must be in [max_file_mb=50.0",
    ),
    "logging keep": ("[logging]\nkeep = 1\n", "logging.keep", "2..100000"),
    "model interval": ("[model]\nsave_interval_s = 0.5\n", "model.save_interval_s", "0 (off)"),
    "signing link id": ("[signing]\nlink_id = 256\n", "signing.link_id", "0..255"),
    "signing key format": ("[signing]\nkey_format = 'base64'\n", "signing.key_format", "one of"),
    "signing without key": (
        "[signing]\nenabled = true\ncredential_name = ''\n",
        "signing.key_file",
        "set key_file or credential_name",
    ),
    "debug hang": ("[debug]\nhang_s = 0.0\n", "debug.hang_s", "(0, 3600]"),
    "control mode": ("[control]\nmode = 'watch'\n", "control.mode", "must be one of"),
    "shadow PWM range": (
        "[control.shadow]\npwm_min = 1900.0\npwm_max = 1100.0\n",
        "control.shadow.pwm_max",
        "pwm_min < pwm_max",
    ),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_every_error_class_names_the_key(tmp_path, case):
    text, key, message = CASES[case]
    path = tmp_path / "c.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_service_config(path)
    assert exc.value.field == key
    assert message in exc.value.reason
    status, lines = check_config(path)
    assert status == 2 and len(lines) == 1
    assert f"{key}: " in lines[0] and message in lines[0]


def test_missing_file(tmp_path):
    status, lines = check_config(tmp_path / "nope.toml")
    assert status == 2 and "file not found" in lines[0] and "nope.toml" in lines[0]


def test_toml_syntax_error(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[link\nurl = 'x'\n")
    status, lines = check_config(path)
    assert status == 2 and "not valid TOML" in lines[0] and "line 1" in lines[0]


def test_empty_file_is_the_defaults_and_ok(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("# nothing\n")
    assert load_service_config(path) == ServiceConfig()
    status, lines = check_config(path)
    assert status == 0 and lines[0] == f"OK: {path}"
    text = "\n".join(lines)
    assert "4 rotors (quadrotor)" in text and "signing: off" in text


def test_a_signing_key_run_cannot_read_fails_the_check_too(tmp_path):
    """``run`` refuses a missing key; so must ``check-config`` (the unit's ExecStartPre=)."""
    path = tmp_path / "c.toml"
    path.write_text(f"[signing]\nenabled = true\nkey_file = '{tmp_path / 'missing.key'}'\n")
    status, lines = check_config(path)
    assert status == 2 and len(lines) == 1
    assert "signing.key_file" in lines[0] and "missing.key" in lines[0]
    (tmp_path / "missing.key").write_text("ab" * 32)
    assert check_config(path)[0] == 0


def test_fault_injection_is_flagged(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[debug]\nallow_fault_injection = true\n")
    status, lines = check_config(path)
    assert status == 0 and any("never on a vehicle" in line for line in lines)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "companion", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )


def test_check_config_command(tmp_path):
    good = _cli("check-config", str(ROOT / "deploy" / "companion.example.toml"))
    assert good.returncode == 0, good.stderr
    assert good.stdout.startswith("OK: ") and "/dev/serial0" in good.stdout
    bad_path = tmp_path / "bad.toml"
    bad_path.write_text("[control.lateral]\nkd = 100.0\n")
    bad = _cli("check-config", str(bad_path))
    assert bad.returncode == 2
    assert "control.lateral.kd" in bad.stderr and "must be below" in bad.stderr
    missing = _cli("check-config", str(tmp_path / "none.toml"))
    assert missing.returncode == 2 and "file not found" in missing.stderr


@pytest.mark.parametrize(
    ("url", "words"),
    [
        ("udpin:127.0.0.1", "expected udpin:HOST:PORT"),
        ("udpin:127.0.0.1:99999", "port 99999 is outside 0..65535"),
        ("udpout:127.0.0.1:0", "port 0 is outside 1..65535"),
        ("udpin:10.99.99.99:14540", "cannot listen on 10.99.99.99"),
        ("hello world", "must be udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or a serial"),
        ("udpout:no-such-host.invalid:14540", "cannot resolve 'no-such-host.invalid'"),
        ("", "must be udpin:HOST:PORT"),
    ],
)
def test_a_link_url_run_cannot_use_is_refused_by_check_config(tmp_path, url, words):
    path = tmp_path / "c.toml"
    path.write_text(f"[link]\nurl = {url!r}\n")
    status, lines = check_config(path)
    assert status == 2 and len(lines) == 1
    assert f"link.url: {words}" in lines[0], lines


@pytest.mark.parametrize(
    "url", ["udpin:127.0.0.1:14540", "udpin:0.0.0.0:14540", "udpout:127.0.0.1:14540",
            "udp:localhost:14540", "tcp:127.0.0.1:5760", "/dev/serial0", "/dev/ttyACM0,57600"],
)  # fmt: skip
def test_the_link_urls_the_docs_give_pass(tmp_path, url):
    path = tmp_path / "c.toml"
    path.write_text(f"[link]\nurl = {url!r}\n")
    status, lines = check_config(path)
    assert status == 0, lines


@pytest.mark.parametrize(
    ("table", "words"),
    [
        ("listen = ['tcp/127.0.0.1:99999']",
         "listen: 'tcp/127.0.0.1:99999': expected tcp/HOST:PORT with a port in 0..65535"),
        ("listen = ['tcp/127.0.0.1']", "listen: 'tcp/127.0.0.1': expected tcp/HOST:PORT"),
        ("connect = ['tls/router.example:0']",
         "connect: 'tls/router.example:0': expected tls/HOST:PORT with a port in 1..65535"),
        ("listen = ['7447']", "listen: not a Zenoh endpoint (PROTOCOL/ADDRESS): '7447'"),
        ("listen = ['tcp/10.99.99.99:7447']",
         "listen: 'tcp/10.99.99.99:7447': 10.99.99.99 is not an address of this machine"),
        ("connect = ['tcp/no-such-host.invalid:7447']",
         "connect: 'tcp/no-such-host.invalid:7447': host 'no-such-host.invalid' does not"),
    ],
)  # fmt: skip
def test_a_telemetry_endpoint_run_cannot_use_is_refused_by_check_config(tmp_path, table, words):
    path = tmp_path / "c.toml"
    path.write_text(f"[telemetry]\n{table}\n")
    status, lines = check_config(path)
    assert status == 2 and len(lines) == 1, lines
    assert f"telemetry.{words}" in lines[0], lines


@pytest.mark.parametrize(
    "endpoints",
    ["listen = ['tcp/[::1]:7447', 'udp/0.0.0.0:0']", "listen = ['unixsock-stream/tmp/z.sock']",
     "mode = 'client'\nlisten = []\nconnect = ['tls/localhost:7447#root_ca_certificate=ca.pem']"],
)  # fmt: skip
def test_the_telemetry_endpoints_zenoh_takes_pass(tmp_path, endpoints):
    path = tmp_path / "c.toml"
    path.write_text(f"[telemetry]\n{endpoints}\n")
    status, lines = check_config(path)
    assert status == 0, lines
    assert any(line.startswith("  telemetry: adaptive/vehicle1/*, Zenoh") for line in lines)


def test_a_telemetry_port_taken_now_is_a_warning_of_check_config(tmp_path):
    """``companion run`` starts without telemetry when its listen port is taken (by a Zenoh
    router, say): check-config says so, and still passes (a running companion holds it too)."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        path = tmp_path / "c.toml"
        path.write_text(f"[telemetry]\nlisten = ['tcp/127.0.0.1:{port}']\n")
        status, lines = check_config(path)
    assert status == 0, lines
    assert f"WARNING: telemetry.listen tcp/127.0.0.1:{port} is in use now" in lines[-1]
    status, lines = check_config(path)  # released
    assert status == 0 and not any("WARNING" in line for line in lines), lines


def test_an_address_this_machine_lacks_ends_the_start_instead_of_retrying():
    """The link's first open: an address not on this machine is a ConfigError (exit 2 from
    ``companion run``), not a warning repeated every reconnect interval."""
    from companion.autopilot.mavlink_config import LinkConfig
    from companion.autopilot.mavlink_link import AutopilotLink
    from companion.io.clock import RealtimeClock

    link = AutopilotLink(LinkConfig(url="udpin:10.99.99.99:14540"), RealtimeClock())
    with pytest.raises(ConfigError, match=r"^link\.url: cannot listen on 10\.99\.99\.99"):
        link.open()
    link.close()


@pytest.mark.parametrize(("table", "key"), [("model", "path"), ("sequence", "run_state")])
def test_a_state_file_the_service_cannot_write_is_refused_naming_the_key(tmp_path, table, key):
    (tmp_path / "a-directory").mkdir()
    (tmp_path / "a-file").write_text("")
    cases = {
        str(tmp_path / "a-directory"): "it is a directory",
        str(tmp_path / "a-file" / "x.json"): "Not a directory",
        "/dev/null": "not a regular file",
    }
    for value, words in cases.items():
        path = tmp_path / "c.toml"
        path.write_text(f"[{table}]\n{key} = {value!r}\n")
        status, lines = check_config(path)
        assert status == 2 and f"{table}.{key}: " in lines[0] and words in lines[0], lines
    for fine in (tmp_path / "new" / "dir" / "state.json", tmp_path / "a-file"):
        path.write_text(f"[{table}]\n{key} = {str(fine)!r}\n")
        assert check_config(path)[0] == 0


def test_an_unwritable_state_directory_is_refused(tmp_path, monkeypatch):
    """As a user who may not write there (os.access says no; root may write anywhere)."""
    import os

    real = os.access
    locked = tmp_path / "locked"
    locked.mkdir()
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p) == str(locked) else real(p, m))
    path = tmp_path / "c.toml"
    path.write_text(f"[sequence]\nrun_state = {str(locked / 'rs.json')!r}\n")
    status, lines = check_config(path)
    assert status == 2 and "sequence.run_state: " in lines[0] and "not writable" in lines[0]


def test_a_model_that_is_not_saved_is_not_checked(tmp_path):
    (tmp_path / "a-directory").mkdir()
    path = tmp_path / "c.toml"
    path.write_text(f"[model]\nsave = false\npath = {str(tmp_path / 'a-directory')!r}\n")
    assert check_config(path)[0] == 0


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("heartbeat_timeout = 1e9", "link.heartbeat_timeout: must be at most 10 s"),
        ("attitude_rate_hz = 1e6", "link.attitude_rate_hz: must be at most 1000 Hz"),
        ("unused_streams = ['NOT_A_MESSAGE']", "link.unused_streams[0]: must be the name of a"),
    ],
)
def test_link_timings_and_stream_names_are_bounded(tmp_path, text, words):
    path = tmp_path / "c.toml"
    path.write_text(f"[link]\n{text}\n")
    status, lines = check_config(path)
    assert status == 2 and words in lines[0], lines


def test_a_flags_value_is_named_by_its_flag_not_by_the_file(tmp_path, capsys):
    from companion.cli import main

    path = tmp_path / "c.toml"
    path.write_text("")
    assert main(["run", "--config", str(path), "--adapt-after", "nan"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("companion: bad --adapt-after: sequence.adapt_after: "), err
    assert str(path) not in err


def test_a_key_is_named_once(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[autopilot]\nbackend = "px4-dds"\npx4_version = "1.16"\ndomain_id = 500\n')
    status, lines = check_config(path)
    assert status == 2 and lines[0].count("autopilot.domain_id") == 1, lines
    assert "autopilot.domain_id: must be in 0..232, not 500" in lines[0]


def test_the_command_client_names_its_timeout_flag_and_a_directory(tmp_path, capsys):
    from companion.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["command", "--timeout", "-1", "status"])
    assert stop.value.code == 2 and "--timeout" in capsys.readouterr().err
    d = tmp_path / "d"
    d.mkdir()
    assert main(["command", "--socket", str(d), "--timeout", "0.5", "status"]) == 1
    err = capsys.readouterr().err
    assert f"nothing serves {d} (a directory)" in err, err


def test_the_command_help_lists_trajectory(capsys):
    from companion.cli import main

    with pytest.raises(SystemExit):
        main(["command", "--help"])
    assert "trajectory NAME" in capsys.readouterr().out


def test_one_thrust_to_weight_range_and_message_in_every_check(tmp_path):
    from companion.service.config_check import check_vehicle_config

    path = tmp_path / "c.toml"
    path.write_text('[estimate]\nairframe = "quad_x"\narm = 0.2\nmass = 3.0\ngamma = 2.0\n'
                    "k = 1.25e-5\nb = 2e-7\nomega_max = 820.0\n")  # fmt: skip
    status, lines = check_config(path)
    vstatus, vlines = check_vehicle_config(path)
    assert status == vstatus == 2
    assert lines[0].endswith(vlines[-1].removeprefix("FAIL: ")), (lines, vlines)
    assert "outside [1.3, 15]" in lines[0]
