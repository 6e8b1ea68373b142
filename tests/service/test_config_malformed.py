"""Malformed configuration files: ``companion check-config`` and ``companion run`` refuse each
with one line naming the key or the file, exit 2, never a traceback -- and they agree, since
both call :func:`companion.service.config_check.checked_config`."""

from __future__ import annotations

import os
import random
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.cli import build_parser, main, run_config
from companion.core.errors import ConfigError
from companion.service.config_check import check_config

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = (ROOT / "deploy" / "companion.example.toml").read_text()
LEAF = re.compile(r"^(\w+) = ", re.MULTILINE)


def example_with(key: str, value: str, table: str | None = None) -> str:
    """The example configuration with ``key``'s first line (after ``[table]``) set to
    ``value``."""
    start = EXAMPLE.index(f"\n[{table}]\n") if table else 0
    m = re.compile(rf"^{key} = .*$", re.MULTILINE).search(EXAMPLE, start)
    assert m, key
    return EXAMPLE[: m.start()] + f"{key} = {value}" + EXAMPLE[m.end() :]


def tables_and_keys() -> list[tuple[str, str]]:
    """(table, key) of every leaf key line of the example."""
    out, table = [], ""
    for line in EXAMPLE.splitlines():
        if line.startswith("["):
            table = line.strip("[]")
        elif m := LEAF.match(line):
            out.append((table, m.group(1)))
    return out


# name -> (file content, or a callable making the path; words the error must contain)
CORPUS: dict[str, tuple[object, tuple[str, ...]]] = {
    "random binary": (random.Random(1).randbytes(3000), ("not UTF-8",)),
    "a UTF-16 byte-order mark": (b"\xff\xfe" + EXAMPLE.encode(), ("not UTF-8",)),
    "a 5,000-digit integer": (
        example_with("keep", "9" * 5000, "logging").encode(),
        ("not usable TOML", "an integer of more than"),
    ),
    "a 4,000-digit integer for a float": (
        example_with("max_altitude", "9" * 4000, "mission").encode(),
        ("mission.max_altitude", "must be finite"),
    ),
    "a 4,000-digit integer for an integer": (
        example_with("baud", "9" * 4000, "link").encode(),
        ("link.baud", "out of range"),
    ),
    "mass = 1e308": (example_with("mass", "1e308").encode(), ("estimate.mass", "kilograms")),
    "mass = 1e-300": (example_with("mass", "1e-300").encode(), ("estimate.mass",)),
    "omega_max = 1e200": (example_with("omega_max", "1e200").encode(), ("estimate", "overflows")),
    "b = 1e300": (example_with("b", "1e300").encode(), ("estimate.b", "b / k")),
    "b = 1e-300": (example_with("b", "1e-300").encode(), ("estimate.b", "b / k")),
    "gamma = 1e300": (example_with("gamma", "1e300").encode(), ("estimate.gamma",)),
    "huge rotor arms": (
        example_with(
            "positions", "[[1e300, 1e300], [-1e300, 1e300], [1e300, -1e300], [-1e300, -1e300]]"
        ).encode(),
        ("estimate",),
    ),  # fmt: skip
    "NUL bytes": (EXAMPLE.encode().replace(b"\n[link]", b"\n\x00[link]"), ("not valid TOML",)),
    "deep nesting": (b"x = " + b"[" * 100_000, ("TOML",)),
    "truncated": (EXAMPLE[: EXAMPLE.index("[control.gains]") + 9].encode(), ("not valid TOML",)),
    "duplicate key": ((EXAMPLE + "\n[link]\nbaud = 57600\n").encode(), ("not valid TOML",)),
    "a newline in a key": (b'"a\\nb" = 1\n', ("unknown key",)),
    "a date for a number": (
        example_with("max_altitude", "1979-05-27T07:32:00Z", "mission").encode(),
        ("mission.max_altitude", "must be a number"),
    ),
    "too large": (b"#" * 2_000_001, ("too large",)),
    "a takeoff above the ceiling": (
        example_with("takeoff_altitude", "3.5", "mission").encode(),
        ("mission.takeoff_altitude",),
    ),
    "a hover point outside the arena": (
        example_with("x", "5.0", "mission").encode(),
        ("mission.x", "arena_x"),
    ),
    "missing signing key": (
        example_with("enabled", "true", "signing")
        .replace('key_file = ""', 'key_file = "/nonexistent.key"')
        .encode(),
        ("signing.key_file", "/nonexistent.key"),
    ),
    "missing telemetry password file": (
        example_with("auth_password_file", '"/nonexistent.pw"', "telemetry").encode(),
        ("telemetry.auth_",),
    ),
    "an unknown command group": (
        example_with("group", '"no-such-group-here"', "commands")
        .replace("[commands]\n# serve", "[commands]\nenabled = true\n# serve", 1)
        .replace(
            "\nenabled = false\n# relative: under the runtime", "\n# relative: under the runtime", 1
        )
        .encode(),
        ("commands.group", "no such group"),
    ),  # fmt: skip
    "mocap on an address not of this machine": (
        example_with("listen", '"192.0.2.1:14600"', "mocap").encode(),
        ("mocap.listen", "192.0.2.1"),
    ),
    "an unresolvable mocap source": (
        example_with("allowed_sources", '["no-such-host.invalid"]', "mocap").encode(),
        ("mocap.allowed_sources", "no-such-host.invalid"),
    ),
    "an empty mocap source": (
        example_with("allowed_sources", '["192.168.1.10", ""]', "mocap").encode(),
        ("mocap.allowed_sources", "empty"),
    ),
    "a log directory under a regular file": (
        lambda tmp: _logs_under_a_file(tmp),
        ("logging.directory", "not a directory"),
    ),
    "a directory": (lambda tmp: tmp, ("is a directory",)),
    "a named pipe": (lambda tmp: _fifo(tmp / "fifo"), ("not a regular file",)),
    "a missing file": (lambda tmp: tmp / "none.toml", ("file not found",)),
}


def _logs_under_a_file(tmp: Path) -> Path:
    (tmp / "a-file").write_text("")
    path = tmp / "c.toml"
    path.write_text(example_with("directory", f'"{tmp / "a-file" / "logs"}"', "logging"))
    return path


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


def make(tmp_path: Path, name: str) -> Path:
    content, _ = CORPUS[name]
    if callable(content):
        return content(tmp_path)
    path = tmp_path / "c.toml"
    path.write_bytes(content)
    return path


@pytest.fixture
def no_flight(monkeypatch):
    """``companion run`` must stop at the configuration: reaching the service is a failure."""

    def refuse(*args, **kwargs):
        raise AssertionError("the service was started with a malformed configuration")

    monkeypatch.setattr("companion.service.service.run_service", refuse)


def assert_one_line_error(status: int, err: str, words: tuple[str, ...], path: Path) -> None:
    assert status == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0][:400])
    assert str(path) in lines[0] or re.search(r"\w+\.\w+: ", lines[0]), lines[0][:400]


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_every_malformed_file_is_one_line_in_both_commands(tmp_path, capsys, no_flight, name):
    path = make(tmp_path, name)
    words = CORPUS[name][1]
    status = main(["check-config", str(path)])
    assert_one_line_error(status, capsys.readouterr().err, words, path)
    status = main(["run", "--config", str(path)])
    assert_one_line_error(status, capsys.readouterr().err, words, path)


@pytest.mark.parametrize(("table", "key"), tables_and_keys())
def test_a_wrong_value_for_any_key_names_that_key_in_both_commands(tmp_path, capsys, no_flight,
                                                                   table, key):  # fmt: skip
    """Every key of the example given an inline table, which no key accepts."""
    path = tmp_path / "c.toml"
    path.write_text(example_with(key, "{ wrong = 1 }", table))
    for argv in (["check-config", str(path)], ["run", "--config", str(path)]):
        status = main(argv)
        err = capsys.readouterr().err
        assert_one_line_error(status, err, (f"{table}.{key}: ",), path)


@pytest.mark.parametrize(
    "name", ["random binary", "a UTF-16 byte-order mark", "a 5,000-digit integer", "a directory",
             "mass = 1e308", "missing signing key"],
)  # fmt: skip
def test_the_installed_commands_print_no_traceback(tmp_path, name):
    """The same as real processes (the unit's ExecStartPre= and ExecStart=)."""
    path = make(tmp_path, name)
    for args in (["check-config", str(path)], ["run", "--config", str(path)]):
        proc = subprocess.run([sys.executable, "-m", "companion", *args], capture_output=True,
                              text=True, timeout=60, cwd=tmp_path)  # fmt: skip
        assert_one_line_error(proc.returncode, proc.stderr, CORPUS[name][1], path)
        assert proc.stdout == ""


@pytest.mark.parametrize(
    ("name", "key"),
    [("mocap on an address not of this machine", "mocap.listen"),
     ("an unresolvable mocap source", "mocap.allowed_sources"),
     ("a log directory under a regular file", "logging.directory")],
)  # fmt: skip
def test_what_the_machine_refuses_at_start_is_one_line_even_past_the_check(
    tmp_path, capsys, monkeypatch, name, key
):
    """Should the machine change between the check and the start (an address removed, a name
    no longer resolving), the service's own start refuses the same files with the same line."""
    monkeypatch.setattr("companion.service.config_check.check_machine", lambda cfg: None)
    text = make(tmp_path, name).read_text()
    if key != "logging.directory":
        text = text.replace('directory = "logs"', f'directory = "{tmp_path / "logs"}"', 1)
    text = text.replace("[telemetry]\n# publish telemetry over Zenoh\nenabled = true",
                        "[telemetry]\nenabled = false", 1)  # fmt: skip
    path = tmp_path / "past-the-check.toml"
    path.write_text(text.replace('"run-state.json"', f'"{tmp_path / "run-state.json"}"', 1))
    status = main(["run", "--config", str(path), "--no-commands"])
    assert_one_line_error(status, capsys.readouterr().err, (key,), path)


def mutate(text: bytes, edits: list[tuple[int, int, int]]) -> bytes:
    data = bytearray(text)
    for kind, pos, byte in edits:
        i = pos % (len(data) + 1)
        if kind == 0 and i < len(data):
            data[i] = byte
        elif kind == 1:
            data.insert(i, byte)
        elif i < len(data):
            del data[i]
    return bytes(data)


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.lists(st.tuples(st.integers(0, 2), st.integers(0, 10**6), st.integers(0, 255)),
                min_size=1, max_size=8))  # fmt: skip
def test_byte_mutations_of_the_example_agree_in_both_commands(tmp_path, edits):
    """``check-config`` passes exactly the files ``run`` accepts; a refusal is one line."""
    path = tmp_path / "m.toml"
    path.write_bytes(mutate(EXAMPLE.encode(), edits))
    status, lines = check_config(path)
    args = build_parser().parse_args(["run", "--config", str(path)])
    try:
        run_config(args)
        run_ok = True
    except ConfigError:
        run_ok = False
    assert (status == 0) == run_ok, lines
    if status:
        assert len(lines) == 1 and "\n" not in lines[0]
