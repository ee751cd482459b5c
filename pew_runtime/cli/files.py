"""Files a user names (a config, a spec, a manifest, a zenoh config, a bag's sidecar, a map) are
read as data: a regular file, at most a given size, read once.

``--config /dev/zero`` would otherwise read until memory runs out, a FIFO would block the
start for good, and a directory or a device would end in an error from deep inside a parser.
:func:`read_user_bytes` opens the file without blocking (``O_NONBLOCK``: a FIFO's open does not
wait for a writer), refuses anything but a regular file, and reads at most ``limit + 1`` bytes,
so a file larger than ``limit`` (or one growing while it is read) is refused before it is held
in memory. The refusal is :class:`UserFileError`, whose message is a clause for the caller's
own sentence: ``config /dev/zero`` + ``is not a regular file (a character device)``.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

MAX_CONFIG_BYTES = 1 << 20  # TOML configs, spec and manifest JSON, zenoh JSON5: a few kB each

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISSOCK, "a socket"),
)


class UserFileError(ValueError):
    """A named file that is not a regular file, or is larger than its limit."""


def _size(n: int) -> str:
    return f"{n / (1 << 20):.1f} MiB" if n >= 1 << 20 else f"{n} bytes"


def read_user_bytes(path: str | Path, limit: int = MAX_CONFIG_BYTES) -> bytes:
    """The contents of the regular file ``path``, at most ``limit`` bytes.

    Raises :class:`UserFileError` for a file of another kind or a larger one, and ``OSError``
    (missing, unreadable) as ``open`` does."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = next((name for test, name in _KINDS if test(mode)), "not a file")
            raise UserFileError(f"is not a regular file ({kind})")
        size = os.fstat(fd).st_size
        if size > limit:
            raise UserFileError(f"is {_size(size)}, more than the {_size(limit)} allowed")
        chunks, total = [], 0
        while total <= limit:
            chunk = os.read(fd, min(limit + 1 - total, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > limit:  # it grew while being read
            raise UserFileError(f"is more than the {_size(limit)} allowed")
        return b"".join(chunks)
    finally:
        os.close(fd)


def read_user_text(path: str | Path, limit: int = MAX_CONFIG_BYTES) -> str:
    """:func:`read_user_bytes` decoded as UTF-8 (``UnicodeDecodeError`` as ``bytes.decode``)."""
    return read_user_bytes(path, limit).decode("utf-8")
