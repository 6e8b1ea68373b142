"""PX4's time as the uXRCE-DDS bridge shows it: one clock for every topic, checked per sample.

PX4 stamps every sample with its own time, and the bridge shifts every ``timestamp`` alike
(docs/px4-dds.md, "Timestamps"), so the samples of all topics lie on one clock.
:class:`Px4Time` holds the newest ``timestamp`` of that clock (the reference) and judges each
sample against it before the backend believes the sample:

* :data:`AHEAD` -- more than ``ahead_us`` past the reference plus the time that has passed
  since the sample that set it arrived: a future stamp.  No transport delivers a sample before
  PX4 took it, so it is refused, and it never becomes the reference.  (In lockstep PX4's time
  runs faster than the arrivals, but only by one step per motor sample, well within the bound.)
* :data:`BEHIND` -- more than ``behind_us`` before the reference: a stamp of another, older
  clock (a replay, a zero stamp).
* otherwise it fits, and a later stamp moves the reference on.

This is the pattern of the mocap receiver's :class:`~companion.io.rx_stamps.SenderClock`,
which cannot serve here as it is: PX4's topics interleave with equal stamps, and in lockstep
PX4's time runs faster than the arrivals.  As there, refused samples that agree with one
another are tracked as candidate clocks (at most ``candidates``); a candidate replaces the
reference once it has taken ``resync_samples`` samples arriving over at least ``resync_s``
while no sample fitted the reference (a fitting sample drops every candidate).  So PX4
rebooting (its clock starts from zero) or a time-sync step of the bridge is followed within
``resync_s``, whether or not the link was lost meanwhile (:attr:`Px4Time.restarts` counts it),
while one stray stamp, far ahead or far behind, costs that sample alone for as long as PX4's
real stream lives.
"""

from __future__ import annotations

from dataclasses import dataclass, field

FITS = ""
AHEAD = "clock_ahead"  # later than PX4's clock can be: a future stamp
BEHIND = "stale"  # further back than PX4's clock: an old stamp (counted as stale)


@dataclass
class _Clock:
    """One hypothesis of PX4's clock: its newest stamp and when that arrived."""

    newest_us: int
    newest_at: float
    first_at: float
    samples: int = 1

    def judge(self, t_us: int, arrived_at: float, ahead_us: int, behind_us: int) -> str:
        passed_us = max(0.0, arrived_at - self.newest_at) * 1e6
        if t_us > self.newest_us + ahead_us + passed_us:
            return AHEAD
        if t_us < self.newest_us - behind_us:
            return BEHIND
        return FITS

    def take(self, t_us: int, arrived_at: float) -> None:
        """Learn from a fitting sample. The newest stamp's arrival is the earliest that the
        samples so far imply (its own, or the previous newest's advanced by PX4's time since),
        so one late delivery does not make the samples after it look early."""
        if t_us > self.newest_us:
            implied = self.newest_at + (t_us - self.newest_us) * 1e-6
            self.newest_at = min(arrived_at, implied)
            self.newest_us = t_us
        self.samples += 1


@dataclass
class Px4Time:
    """The reference of PX4's time over every topic read; see the module docstring.

    ``ahead_us`` / ``behind_us``: how far (us of PX4's time) a stamp may lie past / before the
    reference and still be of PX4's clock."""

    ahead_us: int
    behind_us: int
    resync_samples: int = 10
    resync_s: float = 0.2
    candidates: int = 4
    restarts: int = 0  # candidate clocks taken over (PX4 rebooted, a time-sync step)
    _current: _Clock | None = None
    _candidates: list[_Clock] = field(default_factory=list)

    @property
    def newest_us(self) -> int:
        """The newest stamp of PX4's clock (-1: none yet)."""
        return -1 if self._current is None else self._current.newest_us

    def place(self, t_us: int, arrived_at: float) -> str:
        """Judge a sample stamped ``t_us`` (PX4, us) that arrived at ``arrived_at`` (s, the
        arrival clock): :data:`FITS` (the reference learnt from it, or a candidate that has
        just taken over did), else why it is refused."""
        cur = self._current
        if cur is None:
            self._current = _Clock(t_us, arrived_at, arrived_at)
            return FITS
        reason = cur.judge(t_us, arrived_at, self.ahead_us, self.behind_us)
        if reason == FITS:
            cur.take(t_us, arrived_at)
            self._candidates.clear()
            return FITS
        return FITS if self._candidate(t_us, arrived_at) else reason

    def _candidate(self, t_us: int, arrived_at: float) -> bool:
        """Track a refused stamp on the candidate it fits (or a new one); True if that
        candidate has just become the reference."""
        for c in self._candidates:
            if c.judge(t_us, arrived_at, self.ahead_us, self.behind_us) != FITS:
                continue
            c.take(t_us, arrived_at)
            if c.samples < self.resync_samples or arrived_at - c.first_at < self.resync_s:
                return False
            self._current = c
            self._candidates.clear()
            self.restarts += 1
            return True
        if len(self._candidates) >= self.candidates:  # the one seen least goes
            self._candidates.remove(min(self._candidates, key=lambda c: c.samples))
        self._candidates.append(_Clock(t_us, arrived_at, arrived_at))
        return False

    def reset(self) -> None:
        """Forget PX4's clock (a link loss: PX4 may reboot meanwhile)."""
        self._current = None
        self._candidates.clear()
