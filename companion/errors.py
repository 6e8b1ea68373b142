"""Error types shared by the whole project."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration value is invalid.

    ``field`` is the dotted name of the offending key (``estimate.mass``,
    ``gains.lateral.kp``), so the message always says *what* was wrong.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.reason = message
        super().__init__(f"{field}: {message}")
