"""The service's own error types, apart from any module that raises them, so nothing imports upwards to catch one."""

from __future__ import annotations


class ConfigError(ValueError):
    """The configuration cannot be used; the message names the key and the allowed values."""


class UsageError(Exception):
    """A command-line argument or input file that cannot be used; exit code 2."""
