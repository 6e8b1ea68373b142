"""``sitl serve``: bad flags and vehicle files are one line naming the flag or the file."""

from __future__ import annotations

import os

import pytest

from sitl.cli import main as sitl_main


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--control-period", "0"], "--control-period"),
        (["--control-period", "nan"], "--control-period"),
        (["--control-period", "0.0155"], "whole number of physics steps"),
        (["--seed", "-1"], "--seed"),
        (["--duration", "nan"], "--duration"),
        (["--lockstep-timeout", "-1"], "--lockstep-timeout"),
        (["--lockstep-spin", "-1"], "--lockstep-spin"),
        (["--autopilot-flies-for", "-5"], "--autopilot-flies-for"),
        (["--physics-hz", "inf"], "--physics-hz"),
        (["--motor-failure", "8"], "--motor-failure: must be S:I[,J...]"),
        (["--motor-failure", "8:x"], "--motor-failure: must be S:I[,J...]"),
        (["--motor-failure=-1:0"], "--motor-failure: armed seconds must be >= 0"),
        (["--motor-failure", "8:4"], "motor_failure: rotor indices must be in 0..3, got [4]"),
        (["--offboard-bind", "10.99.9.9:1234"], "cannot open its links"),
        (["--serial", "/dev/no-such-serial-device"], "cannot open its links"),
    ],
)
def test_bad_flags_are_one_line_naming_the_flag(argv, words, capsys):
    assert sitl_main(["serve", "--no-gcs", "--no-mocap", "--duration", "1", *argv]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_vehicle_files_name_the_file_and_refuse_unknown_keys(tmp_path, capsys):
    from sitl.plant.vehicle import VEHICLES_DIR

    text = (VEHICLES_DIR / "quad_x.toml").read_text()
    cases = {
        "typo.toml": text.replace("motor_tau", "motor_taux", 1),
        "rotor.toml": text.replace("spin =", "thrust_scale = 0.5\nspin =", 1),
        "estimate.toml": text.replace("\n[estimate]\n", "\n[estimate]\nmas = 3.0\n", 1),
        "latin1.toml": None,
    }
    for name, body in cases.items():
        path = tmp_path / name
        if body is None:
            path.write_bytes("name = 'caf\xe9'\n".encode("latin-1"))
        else:
            path.write_text(body)
        assert sitl_main(["serve", "--no-gcs", "--no-mocap", "--vehicle", str(path)]) == 2
        err = capsys.readouterr().err
        assert str(path) in err and "Traceback" not in err, err
        if body is not None:
            assert "unknown key" in err, err
    unreadable = tmp_path / "unreadable.toml"
    unreadable.write_text(text)
    os.chmod(unreadable, 0)
    if os.geteuid() != 0:  # root reads it anyway
        assert sitl_main(["serve", "--no-gcs", "--vehicle", str(unreadable)]) == 2
        assert str(unreadable) in capsys.readouterr().err
