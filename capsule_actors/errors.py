"""The project's exception tree.

::

    CapsuleError                      base of every expected (operating) error
    ├── BadInput                      input we read is wrong  -> CLI exit 2
    │   ├── ScenarioError             scenario / config file invalid
    │   ├── RecordingError            MCAP file unreadable, truncated, corrupt
    │   ├── DecodeError               a message payload fails validation
    │   └── FrameError                a serial frame fails framing / checksum
    ├── VerificationFailed            replay diverged                   -> exit 1
    ├── UnsafeRun                     the supervisor faulted the run   -> exit 1
    ├── DeviceError                   a device misbehaved (operating error)
    │   ├── DeviceTimeout             no reply within the deadline
    │   ├── DeviceDisconnected        the port went away
    │   └── DeviceRejected            the device refused a command (ERR reply)
    ├── ChannelOverflow               a ``fault``-policy channel overflowed
    ├── SystemFault                   supervision escalated an actor failure
    └── FitError                      a fit could not be made from the data

Programmer errors stay ``AssertionError`` / ``TypeError`` / ``ValueError``
(pure functions raise ``ValueError`` for bad arguments) and are allowed to
produce a traceback: they are bugs. The CLI maps ``ValueError`` raised while
parsing user input to ``BadInput`` at the edge.
"""

from __future__ import annotations


class CapsuleError(Exception):
    """Base class of every expected error; ``exit_code`` is what the CLI returns."""

    exit_code: int = 1


class BadInput(CapsuleError):
    exit_code = 2


class ScenarioError(BadInput):
    pass


class RecordingError(BadInput):
    pass


class DecodeError(BadInput):
    pass


class FrameError(BadInput):
    pass


class VerificationFailed(CapsuleError):
    exit_code = 1


class UnsafeRun(CapsuleError):
    exit_code = 1


class DeviceError(CapsuleError):
    exit_code = 1


class DeviceTimeout(DeviceError):
    pass


class DeviceDisconnected(DeviceError):
    pass


class ChannelOverflow(CapsuleError):
    pass


class SystemFault(CapsuleError):
    pass


class FitError(CapsuleError):
    pass


class DeviceRejected(DeviceError):
    """The device answered with a well-formed refusal (e.g. ``ERR 4 LIMIT``)."""
