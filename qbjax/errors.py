"""Errors qbjax raises for bad input."""


class ConfigError(ValueError):
    """An invalid setting: the message names the file (if any), the field and the problem."""
