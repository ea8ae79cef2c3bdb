"""The project's exceptions: one root, a few specific ones. Each says what was wrong and what to do."""


class HandoverError(Exception):
    """Root of every error this project raises on purpose."""


class DecodeError(HandoverError):
    """Bytes from the bus or a file that are not a valid message of the expected type."""


class ConfigError(HandoverError):
    """A configuration file or flag that cannot be used."""


class RecordingError(HandoverError):
    """An MCAP file that cannot be read or written as asked."""
