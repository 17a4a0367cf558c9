"""Errors a user can fix: a bad argument, preset, input file or device count.

`ConfigError` is a `ValueError` (callers that catch ValueError still do); the CLI reports
it as `error: <message>` with exit status 2, while any other exception is a bug and keeps
its traceback."""


class ConfigError(ValueError):
    """A bad argument or input, named in the message with what would be valid."""
