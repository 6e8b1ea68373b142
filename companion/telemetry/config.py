"""The telemetry's configuration: ``[telemetry]`` of the service's file (docs/telemetry.md)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from companion.core.config_loader import check_positive
from companion.core.errors import ConfigError

#: Zenoh link protocols whose locator address is ``HOST:PORT``
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def endpoint_address(endpoint: str, key: str, listening: bool) -> tuple[str, int] | None:
    """``(host, port)`` of a Zenoh endpoint ``<proto>/<address>[?metadata][#config]`` whose
    protocol is one of :data:`IP_PROTOCOLS` (the brackets of an IPv6 host removed), None for
    another protocol (a Unix socket, a serial line).  ConfigError ``key`` when it is no
    endpoint, or its port is not a number in 1..65535 (0, "any free port", where it listens)."""
    proto, sep, rest = endpoint.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep or not proto or not address:
        raise ConfigError(key, f"not a Zenoh endpoint (PROTOCOL/ADDRESS): {endpoint!r}")
    if proto not in IP_PROTOCOLS:
        return None
    host, colon, port = address.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    lowest = 0 if listening else 1
    if not colon or not host or not port.isdigit() or not lowest <= int(port) <= 65535:
        raise ConfigError(
            key, f"{endpoint!r}: expected {proto}/HOST:PORT with a port in {lowest}..65535"
        )
    return host, int(port)


@dataclass(frozen=True)
class TelemetryConfig:
    """Zenoh telemetry and ground commands (docs/telemetry.md: key expressions, schema, auth).

    Default: peer mode listening on loopback with multicast scouting off; the ground connects.
    Field settings: ``mode = "client"`` with ``connect = ["tcp/ROUTER:7447"]``, TLS endpoints
    (``tls/HOST:PORT`` with ``tls_*`` files), and authentication.  Authentication is Zenoh's
    own: ``usrpwd`` (``auth_user`` / ``auth_password_file`` for this vehicle,
    ``auth_dictionary_file`` with the ``user:password`` lines it accepts) and/or mutual TLS
    (``tls_mtls``).  When either is configured, Zenoh access control is switched on with
    ``default_permission = "deny"``: authenticated peers may subscribe to the telemetry, and only
    ``command_users`` / ``command_cert_common_names`` may query the command queryable.
    """

    enabled: bool = True
    vehicle_id: str = "vehicle1"
    prefix: str = "adaptive"
    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    decimation: int = 1  # publish state / command_u / a_hat every N-th cycle
    status_rate_hz: float = 2.0  # health and timing messages
    queue_size: int = 256  # loop -> publisher thread; the oldest item is dropped when full
    express: bool = False  # Zenoh express (no batching); measured: no gain on loopback
    commands_enabled: bool = False
    auth_user: str = ""
    auth_password_file: str = ""
    auth_dictionary_file: str = ""
    command_users: tuple[str, ...] = ()
    command_cert_common_names: tuple[str, ...] = ()
    tls_root_ca: str = ""
    tls_cert: str = ""
    tls_key: str = ""
    tls_mtls: bool = False

    @property
    def usrpwd(self) -> bool:
        return bool(self.auth_dictionary_file)

    @property
    def authenticated(self) -> bool:
        """True when peers must authenticate (and access control is therefore on)."""
        return self.usrpwd or self.tls_mtls

    def validate(self, prefix: str = "telemetry") -> None:
        for name in ("vehicle_id", "prefix"):
            v = getattr(self, name)
            if not v or any(ch in v for ch in "/*$#? "):
                raise ConfigError(
                    f"{prefix}.{name}",
                    f"must be a non-empty key chunk without / * $ # ? or spaces, got {v!r}",
                )
        if self.decimation < 1:
            raise ConfigError(f"{prefix}.decimation", f"must be >= 1, got {self.decimation}")
        check_positive(f"{prefix}.status_rate_hz", self.status_rate_hz)
        if not (8 <= self.queue_size <= 65536):
            raise ConfigError(f"{prefix}.queue_size", f"must be in 8..65536, got {self.queue_size}")
        if self.enabled and not (self.listen or self.connect):
            raise ConfigError(f"{prefix}.listen", "give at least one listen or connect endpoint")
        for name in ("listen", "connect"):
            for ep in getattr(self, name):
                endpoint_address(ep, f"{prefix}.{name}", listening=name == "listen")
        self._validate_auth(prefix)

    def _validate_auth(self, prefix: str) -> None:
        if self.usrpwd and not (self.auth_user and self.auth_password_file):
            raise ConfigError(
                f"{prefix}.auth_user",
                "usrpwd authentication needs auth_user and auth_password_file "
                "besides auth_dictionary_file",
            )
        if self.tls_mtls and not (self.tls_root_ca and self.tls_cert and self.tls_key):
            raise ConfigError(
                f"{prefix}.tls_mtls", "mutual TLS needs tls_root_ca, tls_cert, tls_key"
            )
        if self.commands_enabled:
            by_user = self.usrpwd and self.command_users
            by_cert = self.tls_mtls and self.command_cert_common_names
            if not (by_user or by_cert):
                raise ConfigError(
                    f"{prefix}.commands_enabled",
                    "ground commands need authentication: auth_dictionary_file with "
                    "command_users, or tls_mtls with command_cert_common_names",
                )
