"""The service's inputs: the autopilot link, the mocap socket and the command socket, read into
the flight core between its cycles (:class:`InputPump`).

**Waiting.**  :meth:`InputPump.poll` is what the clock calls while it waits for the next cycle
(``Clock.wait_until(t, poll, timeout)``): one ``select`` over the sockets that wake the loop,
then whatever is ready is read.  A link without a descriptor (PX4's uXRCE-DDS bridge) is waited
on through its own :meth:`~companion.autopilot.interface.Autopilot.wait`, after the other
sockets were looked at.  The command socket is watched at most once per pass of the loop
(:meth:`InputPump.commands_taken` re-arms it), so a flood of commands cannot spin the loop.

**Reading late.**  In realtime the UDP link (kernel receive stamps), a serial link (the
autopilot's ``time_boot_ms``) and the stamped mocap socket are read once per pass, at the
cycle's deadline (:meth:`InputPump.read_late`), not on every datagram; each sample keeps its
arrival time (:mod:`companion.io.rx_stamps`).

**Forwarding.**  Every mocap position the core accepts is queued and sent to the autopilot
between cycles (:meth:`InputPump.forward_positions`), off the attitude-to-motors path.
"""

from __future__ import annotations

import select

from companion.autopilot.interface import Autopilot
from companion.core.flight import FlightCore
from companion.core.measurements import PositionSample
from companion.io.clock import Clock
from companion.service.command_socket import CommandSocket
from companion.service.mocap_receiver import MocapReceiver
from companion.service.shadow_mode import ShadowMode


class InputPump:
    """Reads the link, the mocap socket and the command socket into the core (one thread)."""

    def __init__(
        self,
        link: Autopilot,
        mocap: MocapReceiver,
        commands: CommandSocket | None,
        core: FlightCore,
        clock: Clock,
        shadow: ShadowMode | None,
    ) -> None:
        self.link = link
        self.mocap = mocap
        self.commands = commands
        self.core = core
        self.clock = clock
        self.shadow = shadow
        self._commands_served = False  # the command socket was read in this pass of the loop
        #: mocap positions the core accepted, with the stream's resets, not yet forwarded
        self._accepted: list[tuple[PositionSample, int]] = []

    def poll(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for input that wakes the loop, and read what is ready."""
        fds: list = [self.commands] if self.commands and not self._commands_served else []
        link_fd = None if self.link.reads_late else self.link.fileno()
        if not self.clock.lockstep and not self.mocap.kernel_stamps:
            fds.append(self.mocap)
        # input without a descriptor (DDS): the others looked at, then the link's own wait
        waits_on_link = link_fd is None and not self.link.reads_late
        try:
            if link_fd is not None:
                fds.append(link_fd)
            if not waits_on_link:
                ready = select.select(fds, [], [], timeout)[0]
            else:
                ready = select.select(fds, [], [], 0)[0] if fds else []
        except (OSError, ValueError):
            ready = []
        if waits_on_link:
            if not ready:
                self.link.wait(timeout)
            self.read_link()
        elif link_fd is not None and link_fd in ready:
            self.read_link()
        if self.mocap in ready:
            self.drain_mocap()
        if self.commands is not None and self.commands in ready:
            self.commands.receive()  # within its budget; applied between cycles
            self._commands_served = True  # not watched again before the next pass

    def read_late(self) -> None:
        """Realtime: the link and the stamped mocap socket, read once per pass of the loop."""
        if self.link.reads_late:
            self.read_link()
        if self.mocap.kernel_stamps:
            self.drain_mocap()

    def read_link(self) -> None:
        """The link's attitude samples into the core (and, in shadow mode, the identifier
        with the autopilot's motor outputs)."""
        shadow = self.shadow
        for sample in self.link.poll():
            self.core.on_attitude(sample)
            if shadow is not None:
                shadow.add_attitude(sample)
        if shadow is not None:
            for outputs in self.link.take_outputs():
                shadow.add_outputs(outputs)

    def drain_mocap(self) -> None:
        """The mocap socket's positions into the core; each it accepts is queued for the
        autopilot (:meth:`forward_positions`)."""
        for sample in self.mocap.poll(self.clock.now()):
            if self.core.on_position(sample):
                self._accepted.append((sample, self.mocap_resets()))

    def forward_positions(self) -> None:
        """The accepted positions to the autopilot
        (:meth:`~companion.autopilot.interface.Autopilot.send_position`), between cycles."""
        queued, self._accepted = self._accepted, []
        for sample, resets in queued:
            self.link.send_position(sample, resets)

    def mocap_resets(self) -> int:
        """Discontinuities of the mocap stream so far: the sender's clock restarted, the
        filter restarted after a gap or re-acquired after a jump (PX4's ``reset_counter``)."""
        c = self.core.positions.counters
        return self.mocap.counters.clock_resyncs + c.restarts + c.reacquired

    def commands_taken(self) -> None:
        """A new pass of the loop: the command socket is watched again."""
        self._commands_served = False

    def rejected_counts(self) -> dict[str, int]:
        """Every input refused so far, by source and reason (``link.*``, ``mocap.*``,
        ``core.*``, ``commands.*``, ``shadow.outputs``)."""
        counts = {f"link.{k}": v for k, v in self.link.counters.rejected().items()}
        counts.update({f"mocap.{k}": v for k, v in self.mocap.counters.rejected().items()})
        counts["core.attitude"] = self.core.rejected_attitude
        positions = self.core.positions.counters.rejected()
        counts.update({f"core.position.{k}": v for k, v in positions.items()})
        if self.commands is not None:
            counts["commands.rejected"] = self.commands.rejected
            counts["commands.unauthorized"] = self.commands.unauthorized
            counts["commands.dropped"] = self.commands.dropped
        if self.shadow is not None:
            counts["shadow.outputs"] = self.shadow.rejected_outputs
        return counts
