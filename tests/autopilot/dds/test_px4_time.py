"""PX4's clock over every topic (companion/autopilot/dds/px4_time.py): future and old stamps
refused without moving it, a restarted clock followed, stray stamps never followed."""

from __future__ import annotations

from companion.autopilot.dds.px4_time import AHEAD, BEHIND, FITS, Px4Time


def _clock() -> Px4Time:
    return Px4Time(ahead_us=100_000, behind_us=3_000_000)


def _stream(clock: Px4Time, t0_us: int, at0: float, n: int, period: float = 0.01) -> list[str]:
    """``n`` samples of a 100 Hz stream on PX4's clock from ``t0_us``, arriving from ``at0``."""
    return [clock.place(t0_us + round(i * period * 1e6), at0 + i * period) for i in range(n)]


def test_a_future_stamp_is_refused_and_never_becomes_the_reference():
    clock = _clock()
    assert set(_stream(clock, 10_000_000, 0.0, 50)) == {FITS}
    for huge in (2**63, 2**64 - 1, 10_490_000 + 20_000_000):
        assert clock.place(huge, 0.5) == AHEAD
    assert clock.newest_us == 10_490_000
    assert set(_stream(clock, 10_500_000, 0.5, 100)) == {FITS}  # the real stream goes on
    assert clock.restarts == 0


def test_time_passing_between_arrivals_is_not_ahead():
    clock = _clock()
    clock.place(1_000_000, 0.0)
    assert clock.place(3_000_000, 2.0) == FITS  # 2 s later, 2 s of PX4's time on
    assert clock.place(3_200_000, 2.05) == AHEAD  # 150 ms of PX4's time in 50 ms


def test_a_late_delivery_does_not_make_the_next_samples_look_early():
    clock = _clock()
    _stream(clock, 1_000_000, 0.0, 10)
    assert clock.place(1_100_000, 0.4) == FITS  # 300 ms late on the link
    assert set(_stream(clock, 1_110_000, 0.11, 10)) == {FITS}


def test_an_old_stamp_is_refused_and_costs_that_sample_alone():
    clock = _clock()
    _stream(clock, 50_000_000, 0.0, 10)
    assert clock.place(0, 0.1) == BEHIND and clock.place(1, 0.1) == BEHIND
    assert set(_stream(clock, 50_100_000, 0.1, 100)) == {FITS}
    assert clock.restarts == 0


def test_a_restarted_clock_is_followed_once_it_alone_speaks():
    """PX4 rebooted within the link's timeout: its clock starts again near zero."""
    clock = _clock()
    _stream(clock, 50_000_000, 0.0, 100)
    got = _stream(clock, 200_000, 1.5, 30)
    assert got[0] == BEHIND and FITS in got and clock.restarts == 1
    first = got.index(FITS)
    assert set(got[first:]) == {FITS} and 0.2 <= first * 0.01 < 0.25
    assert clock.newest_us == 200_000 + 29 * 10_000


def test_a_forward_time_step_is_followed_too():
    clock = _clock()
    _stream(clock, 1_000_000, 0.0, 10)
    got = _stream(clock, 60_000_000, 0.1, 30)
    assert got[0] == AHEAD and got[-1] == FITS and clock.restarts == 1


def test_a_huge_first_stamp_is_left_for_the_real_clock():
    clock = _clock()
    assert clock.place(2**63, 0.0) == FITS  # nothing to judge it against yet
    got = _stream(clock, 5_000_000, 0.01, 30)
    assert got[0] == BEHIND and got[-1] == FITS and clock.newest_us < 2**62


def test_stray_stamps_beside_the_real_stream_are_never_followed():
    clock = _clock()
    for i in range(200):
        assert clock.place(50_000_000 + i * 10_000, i * 0.01) == FITS
        assert clock.place(2**63 - i, i * 0.01 + 0.001) == AHEAD  # a forger's clock
        assert clock.place(i, i * 0.01 + 0.002) == BEHIND  # and a replayer's
    assert clock.restarts == 0


def test_reset_forgets_the_clock():
    clock = _clock()
    _stream(clock, 50_000_000, 0.0, 10)
    clock.reset()
    assert clock.newest_us == -1 and clock.place(1_000, 1.0) == FITS
