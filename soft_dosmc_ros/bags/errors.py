"""The one exception type of the bag layer.

Every failure that a user of a bag can cause (wrong path, damaged file, missing topic,
unknown message type, ...) surfaces as :class:`BagError`. Errors coming from ``rosbags``,
``mcap``, the file system or the YAML parser are translated at the boundary of this package
with ``raise BagError(...) from err``, so a command-line tool can print ``error: <message>``
without a traceback and still keep the cause for debugging.
"""

from __future__ import annotations

from os import PathLike


class BagError(ValueError):
    """A bag cannot be written or read as requested.

    The message always names the bag path and, where one is involved, the topic.
    ``path`` and ``topic`` are also kept as attributes.
    """

    def __init__(self, message: str, *, path: str | PathLike[str] | None = None,
                 topic: str | None = None) -> None:
        super().__init__(message)
        self.path = None if path is None else str(path)
        self.topic = topic


def bag_error(path: str | PathLike[str], message: str, *, topic: str | None = None) -> BagError:
    """Build a :class:`BagError` whose text starts with the bag (and topic) it is about."""
    where = f"bag {str(path)!r}"
    if topic is not None:
        where += f", topic {topic!r}"
    return BagError(f"{where}: {message}", path=path, topic=topic)
