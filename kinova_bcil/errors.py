"""The project's typed errors. Every failure a user can cause or meet ends as one of these, never a traceback."""


class BcilError(Exception):
    """Base of every error the CLI turns into one clear line and a non-zero exit."""


class ConfigError(BcilError):
    """A configuration file or value is invalid."""


class ProtocolError(BcilError):
    """A frame does not decode to a valid Gen2 actuator message."""


class TransportError(BcilError):
    """The CAN bus could not be opened, written or read."""


class ReplyTimeout(TransportError):
    """A joint did not answer in time."""


class SafetyError(BcilError):
    """A limit, a watchdog or a sanity check stopped the arm."""


class ReadingRefused(SafetyError):
    """A complete set of replies arrived but a value is outside the physical range: a corrupted frame or a sensor
    fault. The runner treats it like a missed reply (docs/safety.md)."""


class RecordingError(BcilError):
    """An HDF5 episode file cannot be written or read."""


class RecordingWarning(UserWarning):
    """Something in an episode file was skipped (a half-made episode): the rest is read, the user is told."""


class LearningError(BcilError):
    """A data set or a checkpoint cannot be used."""


class OutputError(BcilError):
    """An output path a command must not write: one of its inputs, a file of another kind, a place with no disk."""


def first_line(exc: BaseException) -> str:
    """The first non-blank line of an exception's message, or its type's name when it has none: the one line a
    user is shown when a library (h5py, onnx) raises a long, multi-line message."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__
