"""Every error servoid raises on purpose: one tree, each class also the matching built-in.

::

    ServoIdError
    ├── DataShapeError(ServoIdError, ValueError)   malformed arrays, options or payloads
    │   ├── DecodeError                              (core.wire) bytes that are not a sample batch
    │   └── MappingError                             (drivers.mapping) a mapping file that does not map
    ├── UsageError(ServoIdError, ValueError)       a command line or config file that cannot be used:
    │   ├── BusConfigError                           (edge.bus) zenoh endpoints and config files
    │   ├── LoopbackError                            (edge.net) an address beyond this machine
    │   ├── SigningKeyError                          (edge.mavlink) MAVLink 2 signing keys
    │   └── ConfigError                              (service.config) ``servoid serve`` options
    ├── DataFileError(ServoIdError, ValueError)    a data file or log that cannot be read as asked
    │   ├── TlogError                                (drivers.files.tlog)
    │   └── CanLogError                              (drivers.files.canlog)
    └── ResourceError(ServoIdError, OSError)       something to write or open that refuses
        ├── RecordingError                           (edge.recording) the rerun recording
        └── StateError                               (service.state) the state directory

A *legal but weak* data window (too short, not excited, rank deficient) does not raise: the
identifier returns a model whose ``status`` says why (:data:`servoid.core.model.STATUSES`). Every
command turns a :class:`ServoIdError` into exit status 2 and one line on stderr.
"""

from __future__ import annotations


class ServoIdError(Exception):
    """Base class of every servoid error."""


class DataShapeError(ServoIdError, ValueError):
    """Input arrays or options that cannot be used as given (shape, length, NaN/inf, range)."""


class UsageError(ServoIdError, ValueError):
    """A command line or configuration file that cannot be used as given (exit status 2)."""


class DataFileError(ServoIdError, ValueError):
    """A data file or recorded log that cannot be read as asked: missing, unreadable or malformed."""


class ResourceError(ServoIdError, OSError):
    """A file, directory or connection servoid must write or open refuses."""
