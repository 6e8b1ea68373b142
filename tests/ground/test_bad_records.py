"""Damaged logs and recordings: a bad record is counted and dropped, and the user is told."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from companion.ground import convert as convert_module
from companion.ground.cli import main
from companion.ground.convert import convert
from companion.ground.recording import Recorder, file_kind, read_flights
from companion.ground.report import build_report
from companion.logs.flight_series import from_state_log
from companion.logs.mcap_log import read_mcap, record_messages, runs_from_messages
from companion.logs.state_log import read_state_log
from companion.telemetry.messages import encode
from tests.ground.test_ground import fly_and_publish


class NoTelemetry:
    def publish_cycle(self, snap, wake=True) -> None:
        pass


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory) -> Path:
    """A 24 s in-process flight's state log (adaptation on at 8 s), flown once."""
    path = tmp_path_factory.mktemp("flight") / "flight.state.jsonl"
    fly_and_publish(NoTelemetry(), path, duration=24.0, t_on=8.0)
    return path


@pytest.fixture
def log_copy(flight_log, tmp_path) -> Path:
    return Path(shutil.copy(flight_log, tmp_path / "f.state.jsonl"))


def replace_line(path: Path, index: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[index] = text
    path.write_text("\n".join(lines) + "\n")


def a_record(path: Path, index: int) -> dict:
    return json.loads(path.read_text().splitlines()[index])


def as_recording(log_path: Path, out: Path) -> Path:
    """The recording a ground station would have made of the flight in ``log_path``."""
    log = read_state_log(log_path)
    rec = Recorder(out, "adaptive/**")
    for seq, record in enumerate(log.records, start=1):
        for topic, msg in record_messages("vehicle1", seq, record):
            rec.write(f"adaptive/vehicle1/{topic}", encode(msg), 1e9 + record["t"])
    rec.close()
    return out


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


MID = 905  # a line in the middle of the flight


def _damaged(path: Path) -> dict[str, str]:
    rec = a_record(path, MID)
    return {
        "e of 3": json.dumps({**rec, "e": [0.0, 0.0, 0.0]}),
        "e of strings": json.dumps({**rec, "e": ["a", "b", "c", "d"]}),
        "v_prime a string": json.dumps({**rec, "v_prime": "x"}),
        "5000 digits": '{"t":20.0,"x":' + "9" * 5000 + "}",
        "100000 nested": '{"t":20.0,"x":' + "[" * 100_000 + "]" * 100_000 + "}",
        "400 nested": '{"t":20.0,"x":' + "[" * 400 + "]" * 400 + "}",
        "integer beyond 64 bits": json.dumps({**rec, "x": 2**70}),
        "t 1e308": json.dumps({**rec, "t": 1e308}),
        "lone surrogate": json.dumps({**rec, "mode": "\ud800"}),
        "event detail not text": '{"event":"mode","t":3.0,"detail":[1]}',
        "garbled": "{\x00garbage",
    }


DAMAGE = sorted(
    [
        "e of 3",
        "e of strings",
        "v_prime a string",
        "5000 digits",
        "100000 nested",
        "400 nested",
        "integer beyond 64 bits",
        "t 1e308",
        "lone surrogate",
        "event detail not text",
        "garbled",
    ]
)


@pytest.mark.parametrize("damage", DAMAGE)
def test_one_bad_record_is_dropped_and_counted_by_report_convert_and_identify(
    log_copy, tmp_path, damage
):
    whole = build_report(log_copy)
    replace_line(log_copy, MID, _damaged(log_copy)[damage])
    rep = build_report(log_copy)
    assert rep.bad_lines == 1 and rep.truncated == "" and not rep.header_lost
    assert len(rep.series["vehicle1"].t) >= len(whole.series["vehicle1"].t) - 1
    done = convert(log_copy, tmp_path / "out.mcap")
    assert done.bad_lines == 1
    assert read_mcap(tmp_path / "out.mcap").truncated == ""
    assert build_report(tmp_path / "out.mcap").table == rep.table
    assert len(from_state_log(log_copy).t_u) > 100  # companion identify reads it too


def test_report_and_convert_say_on_stderr_what_they_skipped(log_copy, tmp_path, capsys):
    replace_line(log_copy, MID, "{\x00garbage")
    with log_copy.open("a") as fh:
        fh.write('{"t": 99.0, "mode": "ho')  # a write cut off
    rc, out, err = cli(capsys, "report", str(log_copy), "--out", str(tmp_path / "figs"))
    assert rc == 0 and "vehicle1" in out
    assert "2 bad line(s) skipped" in err and "file truncated (last line cut off)" in err
    rc, _, err = cli(capsys, "convert", str(log_copy), str(tmp_path / "o.mcap"))
    assert rc == 0 and "2 bad line(s) skipped" in err and "last line cut off" in err


def test_report_says_a_cut_off_mcap_is_truncated(flight_log, tmp_path, capsys):
    whole = tmp_path / "whole.mcap"
    convert(flight_log, whole)
    cut = tmp_path / "cut.mcap"
    data = whole.read_bytes()
    cut.write_bytes(data[: len(data) * 3 // 4])
    rc, out, err = cli(capsys, "report", str(cut), "--out", str(tmp_path / "figs"))
    assert rc == 0 and "vehicle1" in out
    assert "file truncated (" in err, err
    rc, out, err = cli(capsys, "report", str(whole), "--out", str(tmp_path / "figs"))
    assert rc == 0 and err.count("ground report") == 0, err


def test_a_recording_sample_of_the_wrong_shape_is_dropped_by_convert(flight_log, tmp_path):
    rec = as_recording(flight_log, tmp_path / "r.rec.jsonl")
    line = json.loads(rec.read_text().splitlines()[MID])
    replace_line(rec, MID, json.dumps({**line, "rx": "x"}))
    out = tmp_path / "r.mcap"
    done = convert(rec, out)
    assert done.what == "recording -> mcap" and done.bad_lines == 1
    assert read_mcap(out).truncated == ""
    assert build_report(out).table == build_report(rec).table


def test_a_damaged_header_line_is_counted_and_the_file_read_by_its_records(
    log_copy, flight_log, tmp_path, capsys
):
    data = bytearray(log_copy.read_bytes())
    data[30] = 0
    log_copy.write_bytes(bytes(data))
    assert file_kind(log_copy) == "state-log"
    rep = build_report(log_copy)
    assert rep.header_lost and rep.bad_lines == 1
    assert rep.summaries["f.state"] == build_report(flight_log).summaries["vehicle1"]
    rc, _, err = cli(capsys, "convert", str(log_copy), str(tmp_path / "o.mcap"))
    assert rc == 0 and "header line unreadable" in err, err
    assert file_kind(tmp_path / "o.mcap") == "mcap-state-log"
    rec = as_recording(flight_log, tmp_path / "r.rec.jsonl")
    lines = rec.read_text().splitlines()
    rec.write_text("\n".join([lines[0][:40], *lines[1:]]) + "\n")
    assert file_kind(rec) == "recording"
    got = read_flights(rec)
    assert got.header_lost and got.bad_lines == 1 and len(got.records["vehicle1"]) > 1000


@pytest.mark.parametrize("name", ["empty.jsonl", "empty.mcap", "blank.jsonl"])
def test_an_empty_file_is_called_empty(tmp_path, capsys, name):
    path = tmp_path / name
    path.write_text("\n\n" if name.startswith("blank") else "")
    rc, _, err = cli(capsys, "report", str(path), "--out", str(tmp_path / "figs"))
    assert rc == 2 and f"{path}: empty file" in err, err


def test_a_failed_conversion_leaves_no_output_and_an_existing_one_untouched(
    log_copy, tmp_path, monkeypatch
):
    def half_then_fail(log, out: Path, vid: str) -> int:
        out.write_bytes(b"\x89MCAP0\r\n half a file")
        raise OverflowError("cannot convert float infinity to integer")

    monkeypatch.setattr(convert_module, "state_log_to_mcap", half_then_fail)
    out = tmp_path / "out.mcap"
    with pytest.raises(OverflowError):
        convert(log_copy, out)
    assert not out.exists()
    out.write_bytes(b"kept")
    with pytest.raises(OverflowError):
        convert(log_copy, out, force=True)
    assert out.read_bytes() == b"kept"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.state.jsonl", "out.mcap"]


def test_convert_refuses_an_existing_output_unless_forced(log_copy, tmp_path, capsys):
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"precious")
    rc, _, err = cli(capsys, "convert", str(log_copy), str(out))
    assert rc == 2 and "exists; --force overwrites it" in err
    assert out.read_bytes() == b"precious"
    rc, _, _ = cli(capsys, "convert", str(log_copy), str(out), "--force")
    assert rc == 0 and file_kind(out) == "mcap-state-log"


@pytest.mark.parametrize("suffix", [".jsonl", ".mcap"])
def test_record_refuses_an_existing_file_unless_forced(tmp_path, capsys, suffix):
    keep = tmp_path / f"keep{suffix}"
    keep.write_bytes(b"precious")
    rc, _, err = cli(capsys, "record", str(keep), "--connect", "tcp/127.0.0.1:9", "--duration",
                     "0.1")  # fmt: skip
    assert rc == 2 and f"{keep} exists; --force overwrites it" in err
    assert keep.read_bytes() == b"precious"
    rc, _, err = cli(capsys, "record", str(keep), "--connect", "tcp/127.0.0.1:9", "--duration",
                     "0.1", "--force")  # fmt: skip
    assert rc == 0, err
    assert file_kind(keep) in ("recording", "mcap-recording")


@pytest.mark.parametrize("content", [b"just some text\n" * 50, b""])
def test_a_tlog_without_mavlink_frames_is_refused_and_leaves_nothing(tmp_path, capsys, content):
    tlog = tmp_path / "x.tlog"
    tlog.write_bytes(content)
    out = tmp_path / "x.mcap"
    rc, _, err = cli(capsys, "convert", str(tlog), str(out))
    assert rc == 2 and f"{tlog}: no MAVLink frames" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.tlog"]


def test_a_state_log_named_tlog_is_refused(flight_log, tmp_path, capsys):
    tlog = Path(shutil.copy(flight_log, tmp_path / "state_as.tlog"))
    rc, _, err = cli(capsys, "convert", str(tlog), str(tmp_path / "o.mcap"))
    assert rc == 2 and "no MAVLink frames" in err, err
    assert not (tmp_path / "o.mcap").exists()


# -- a vehicle that restarts while recorded ----------------------------------------------------
def test_runs_split_where_seq_or_t_goes_backwards():
    def msgs(seqs, t0=0.0):
        out = []
        for seq in seqs:
            t = t0 + 0.02 * seq
            out += [("state", {"seq": seq, "t": t, "mode": "hold"}),
                    ("command_u", {"seq": seq, "t": t, "u": [seq]})]  # fmt: skip
        return out

    first, second = msgs([1, 2, 3, 3]), msgs([1, 2])  # a duplicate, then a restart
    runs = runs_from_messages(first + second, drop=())
    assert [[(r["seq"], r["u"]) for r in run] for run in runs] == [
        [(1, [1]), (2, [2]), (3, [3])],
        [(1, [1]), (2, [2])],
    ]
    # t going backwards with seq going on (the service restarted, its seq did not) splits too
    runs = runs_from_messages(msgs([1, 2], t0=50.0) + msgs([3, 4], t0=0.0), drop=())
    assert [[r["seq"] for r in run] for run in runs] == [[1, 2], [3, 4]]


def test_a_restart_while_recording_keeps_the_first_flight(flight_log, tmp_path, capsys):
    rec_path = as_recording(flight_log, tmp_path / "all.rec.jsonl")
    rec = Recorder(tmp_path / "b.jsonl", "adaptive/**")  # run B: idle on the ground
    for seq in range(1, 900):
        idle = {"v": 1, "vehicle": "vehicle1", "seq": seq, "t": 0.02 * seq, "mode": "idle",
                "stream": True}  # fmt: skip
        rec.write("adaptive/vehicle1/state", encode(idle), 2e9)
    rec.close()
    with rec_path.open("a") as fh:
        fh.writelines((tmp_path / "b.jsonl").read_text().splitlines(keepends=True)[1:])
    mcap_path = tmp_path / "all.mcap"
    convert(rec_path, mcap_path)
    alone = build_report(flight_log)
    for path in (rec_path, mcap_path):
        rep = build_report(path)
        assert rep.summaries == {"vehicle1": alone.summaries["vehicle1"]}
        assert "no flying cycles" in rep.skipped["vehicle1#2"]
        rc, out, err = cli(capsys, "report", str(path), "--out", str(tmp_path / "figs"))
        assert rc == 0 and "vehicle1" in out
        assert "vehicle1#2 not reported: " in err and "vehicle1 restarted while recorded" in err
