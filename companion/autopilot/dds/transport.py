"""A thin DDS transport for the service loop: one participant, its readers and writers.

No control logic lives here. The loop calls :meth:`DdsTransport.poll` once per pass and gets
every sample that arrived since the previous pass, per topic, in arrival order, each with its
times; it writes with :meth:`DdsTransport.write`. To sleep until a sample of a reader of
``wake_on`` (default: every reader) arrives it can either

- call :meth:`DdsTransport.wait` (a Cyclone WaitSet on those readers; Cyclone's Python API has
  no file descriptor of its own): Cyclone's receive thread stores the sample and signals the
  waiting thread, with no Python on the receive thread, or
- put :meth:`DdsTransport.fileno` (``wake_fd=True``) into its own ``select``/``poll`` beside
  other sockets: a pipe made readable by a data-available listener on each of those readers,
  and drained by the next :meth:`poll`. Each listener call runs Python on Cyclone's receive
  thread (the GIL, then a pipe write) before the loop wakes: on a 2-core host that added
  about 50 us to a sample's delivery against the WaitSet.

A reader whose samples always come just before another's (body rates before the attitude) need
not wake the loop.

Samples that cannot be decoded are counted per topic (:attr:`DdsTransport.dropped`) and
dropped; the loop keeps running.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication
from cyclonedds.core import (
    Entity,
    InstanceState,
    Listener,
    ReadCondition,
    SampleState,
    ViewState,
    WaitSet,
)
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from companion.autopilot.dds import messages, topics
from companion.autopilot.dds.cyclone_config import check_domain_id, loopback_config
from companion.autopilot.dds.topics import QosProfile, TopicSpec

_DOMAINS: dict[int, tuple[Domain, str]] = {}
_DOMAINS_LOCK = threading.Lock()
_NOT_READ = SampleState.NotRead | ViewState.Any | InstanceState.Any


def open_domain(domain_id: int, config: str) -> Domain:
    """The process's Cyclone domain ``domain_id``, created with ``config`` on first use.

    Cyclone has one domain per id in a process; every participant of that id shares it. A
    second call with another configuration for the same id raises RuntimeError, since it
    would otherwise be silently ignored.
    """
    check_domain_id(domain_id)
    with _DOMAINS_LOCK:
        if domain_id in _DOMAINS:
            domain, existing = _DOMAINS[domain_id]
            if existing != config:
                raise RuntimeError(
                    f"DDS domain {domain_id} is already open in this process with another "
                    "configuration"
                )
            return domain
        domain = Domain(domain_id, config)
        _DOMAINS[domain_id] = (domain, config)
        return domain


def _delete_entity(entity: Entity) -> None:
    """Delete a Cyclone entity now rather than when Python collects it.

    ``Entity.__del__`` is the binding's own deletion (``dds_delete`` once, then forgotten), so
    the later collection of the object does nothing more.
    """
    entity.__del__()


@dataclass(frozen=True, slots=True)
class Received:
    """One sample as the loop sees it.

    ``source_time_ns``: when the remote writer wrote it (SampleInfo source timestamp), on the
    writer's system clock, Unix ns. ``taken_at``: the ``time.monotonic()`` of the
    :meth:`DdsTransport.poll` that returned it. ``arrived_at``: its arrival on the
    ``time.monotonic()`` scale, ``taken_at`` less the sample's age by the system clock (never
    later than ``taken_at``). The age is exact when the writer runs on this host, as the agent
    does (it writes each sample the moment it gets it from PX4); Cyclone's Python API gives no
    reception timestamp of its own.
    """

    data: Any
    source_time_ns: int
    taken_at: float
    arrived_at: float


class DdsTransport:
    """Participant, readers of ``inputs`` and writers of ``outputs`` for PX4 ``px4_version``.

    ``namespace`` is PX4's client namespace (None for none); ``config`` the Cyclone XML
    (default: :func:`~companion.autopilot.dds.cyclone_config.loopback_config` of
    ``domain_id``). ``reader_qos``/``writer_qos`` default to what matches PX4's bridge
    (:mod:`~companion.autopilot.dds.topics`). ``wake_on``: the inputs whose samples end
    :meth:`wait` and make :meth:`fileno` readable (``wake_fd=True``); None: all. Use as a
    context manager or call :meth:`close`.
    """

    def __init__(
        self,
        px4_version: str,
        *,
        domain_id: int = 0,
        namespace: str | None = None,
        config: str | None = None,
        inputs: Iterable[TopicSpec] = topics.INPUTS,
        outputs: Iterable[TopicSpec] = topics.OUTPUTS,
        reader_qos: QosProfile = topics.READER,
        writer_qos: QosProfile = topics.WRITER,
        wake_fd: bool = False,
        wake_on: Iterable[str] | None = None,
    ) -> None:
        inputs = tuple(inputs)
        waking = {spec.name for spec in inputs} if wake_on is None else set(wake_on)
        if unknown := waking - {spec.name for spec in inputs}:
            raise ValueError(f"wake_on names topics that are not inputs: {sorted(unknown)}")
        self.px4_version = messages.px4_release(px4_version)
        self.namespace = topics.check_namespace(namespace)
        self.domain_id = check_domain_id(domain_id)
        open_domain(domain_id, config if config is not None else loopback_config(domain_id))
        self.participant = DomainParticipant(domain_id)
        self._reader_depth = reader_qos.depth
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        listener = None
        if wake_fd:
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
            listener = Listener(on_data_available=self._on_data)
        self.readers: dict[str, DataReader] = {}
        self.writers: dict[str, DataWriter] = {}
        self.types: dict[str, type] = {}
        self.topic_names: dict[str, str] = {}
        self.dropped: dict[str, int] = {}
        self._specs: dict[str, TopicSpec] = {}
        self._topics: list[Topic] = []
        #: per waking reader; referenced: a collected one leaves the set
        self._conditions: dict[str, ReadCondition] = {}
        self._waitset = WaitSet(self.participant)  # the readers of wake_on
        self._publications: BuiltinDataReader | None = None  # made on first other_writers()
        self._publications_changed: ReadCondition | None = None  # a discovery sample unread
        #: the topic of each live publication of another participant, since the last change
        self._other_publications: list[str] | None = None
        reader_q = topics.cyclone_qos(reader_qos)
        writer_q = topics.cyclone_qos(writer_qos)
        for spec in inputs:
            topic = self._topic(spec)
            wakes = spec.name in waking
            waker = listener if wakes else None
            reader = DataReader(self.participant, topic, qos=reader_q, listener=waker)
            self.readers[spec.name] = reader
            if wakes:
                condition = ReadCondition(reader, _NOT_READ)
                self._waitset.attach(condition)
                self._conditions[spec.name] = condition
            self.dropped[spec.name] = 0
        for spec in outputs:
            self.writers[spec.name] = DataWriter(self.participant, self._topic(spec), qos=writer_q)

    def _topic(self, spec: TopicSpec) -> Topic:
        if spec.name in self._specs:
            raise ValueError(f"topic {spec.name} is listed twice")
        cls = messages.idl_type(self.px4_version, spec.message)
        name = topics.topic_name(spec, self.px4_version, self.namespace)
        self._specs[spec.name] = spec
        self.types[spec.name] = cls
        self.topic_names[spec.name] = name
        topic = Topic(self.participant, name, cls)
        self._topics.append(topic)
        return topic

    def _on_data(self, _reader: DataReader) -> None:
        # A full pipe is readable already; a closed one has no reader left to wake.
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"\0")

    def new(self, topic: str, **fields: Any) -> Any:
        """A sample of ``topic``'s type (zeros where ``fields`` gives nothing)."""
        return self.types[topic](**fields)

    def write(self, topic: str, sample: Any) -> None:
        """Write ``sample`` on output ``topic``; TypeError if it is not of that topic's type."""
        writer = self.writers.get(topic)
        if writer is None:
            raise KeyError(f"{topic} is not an output of this transport")
        if type(sample) is not self.types[topic]:
            raise TypeError(
                f"{topic} takes {self.types[topic].__name__} of PX4 {self.px4_version}, "
                f"not {type(sample).__name__}"
            )
        writer.write(sample)

    def poll(self) -> dict[str, list[Received]]:
        """Take every pending sample of every input, without blocking.

        Returns ``{topic: [Received, ...]}`` with every input read (:meth:`drop_input`)
        present (empty lists where nothing came), oldest first. Disposals/unregistrations carry
        no data and are skipped; a sample that fails to decode is counted in :attr:`dropped`
        and skipped.
        """
        self._drain_wake()
        now = time.monotonic()
        now_ns = time.time_ns()
        out: dict[str, list[Received]] = {}
        for name, reader in self.readers.items():
            got: list[Received] = []
            while True:
                try:
                    batch = reader.take(N=self._reader_depth)
                except Exception:  # a sample that does not decode as this type
                    self.dropped[name] += 1
                    break
                for sample in batch:
                    info = sample.sample_info
                    if info.valid_data:
                        age_s = max(0, now_ns - info.source_timestamp) * 1e-9
                        got.append(Received(sample, info.source_timestamp, now, now - age_s))
                if len(batch) < self._reader_depth:
                    break
            out[name] = got
        return out

    def drop_input(self, topic: str) -> None:
        """Stop reading input ``topic``: its reader is deleted (remote writers then send it
        here no more) and :meth:`poll` leaves it out; nothing if it is not read."""
        reader = self.readers.pop(topic, None)
        if reader is None:
            return
        condition = self._conditions.pop(topic, None)
        if condition is not None:
            self._waitset.detach(condition)
            _delete_entity(condition)
        _delete_entity(reader)

    def wait(self, timeout_s: float) -> bool:
        """Block until an input of ``wake_on`` has an unread sample or ``timeout_s`` passes;
        True if one has."""
        return self._waitset.wait(max(0, int(timeout_s * 1e9))) > 0

    def fileno(self) -> int:
        """The read end of the wake pipe (``wake_fd=True``): readable once data has arrived."""
        if self._wake_r is None:
            raise RuntimeError("this transport was made without wake_fd=True")
        return self._wake_r

    def matched(self, topic: str) -> int:
        """How many remote endpoints currently match ``topic``'s reader or writer."""
        if topic in self.readers:
            return len(self.readers[topic].get_matched_publications())
        if topic in self.writers:
            return len(self.writers[topic].get_matched_subscriptions())
        raise KeyError(f"{topic} is not a topic of this transport")

    def other_writers(self, topic: str | TopicSpec) -> int:
        """How many live DDS writers of ``topic``'s name (a topic of this transport, or any
        topic's spec), by DDS discovery, belong to other participants than this one (whether
        or not their QoS matches this transport's)."""
        if isinstance(topic, TopicSpec):
            name = topics.topic_name(topic, self.px4_version, self.namespace)
        else:
            name = self.topic_names[topic]
        return sum(1 for other in self._discovered() if other == name)

    def other_topics(self) -> set[str]:
        """The topic names of every live DDS writer of another participant, by discovery
        (whatever its type or QoS): what PX4's bridge, or anyone else, publishes."""
        return set(self._discovered())

    def _discovered(self) -> list[str]:
        """The topic name of each live publication of another participant, from every
        publication discovery knows (about 1 ms for a few dozen), read again only when
        discovery has said something new since the last read (a writer came, went or changed);
        else the last list, at the cost of one condition check."""
        if self._publications is None:
            self._publications = BuiltinDataReader(self.participant, BuiltinTopicDcpsPublication)
            self._publications_changed = ReadCondition(self._publications, _NOT_READ)
        if self._publications_changed.triggered or self._other_publications is None:
            own = self.participant.guid
            self._other_publications = [
                p.topic_name
                for p in self._publications.read(N=1024)  # every sample, each now read
                if p.participant_key != own and p.sample_info.instance_state == InstanceState.Alive
            ]
        return self._other_publications

    def _drain_wake(self) -> None:
        if self._wake_r is None:
            return
        try:
            while os.read(self._wake_r, 4096):
                pass
        except BlockingIOError:
            pass

    def close(self) -> None:
        """Delete the participant (and with it every reader and writer); idempotent."""
        participant, self.participant = self.participant, None
        if participant is None:
            return
        children = [
            *([self._publications_changed] if self._publications_changed is not None else []),
            *([self._publications] if self._publications is not None else []),
            *self._conditions.values(),
            self._waitset,
            *self.readers.values(),
            *self.writers.values(),
            *self._topics,
        ]
        for entity in [*children, participant]:
            _delete_entity(entity)
        self._conditions.clear()
        self._topics.clear()
        self.readers.clear()
        self.writers.clear()
        self._waitset = None
        self._publications = self._publications_changed = None
        for fd in (self._wake_r, self._wake_w):
            if fd is not None:
                os.close(fd)
        self._wake_r = self._wake_w = None

    def __enter__(self) -> DdsTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
