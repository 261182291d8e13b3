"""What the catalog records of a product file's state on disk, to tell cheaply whether
the file changed since it was written: its size [bytes] and modification time [ns since
the epoch] (``os.stat``'s ``st_size`` and ``st_mtime_ns``).

A file whose stamp differs from the recorded one is re-hashed before it is trusted (a
payload bit flip by an editor, a disk or a copy changes at least one of them); a stamp
can be forged (``os.utime``), so only a full verification (``build --verify-cache``,
``store verify``) proves the payloads.
"""

from __future__ import annotations

import os
from dataclasses import dataclass


@dataclass(frozen=True)
class FileStamp:
    """Size [bytes] and modification time [ns] of a file."""

    size: int
    mtime_ns: int

    @classmethod
    def of(cls, path: str | os.PathLike) -> FileStamp:
        """The stamp of the file at ``path`` now (``OSError`` when it cannot be stat'ed)."""
        st = os.stat(path)
        return cls(int(st.st_size), int(st.st_mtime_ns))


def stamp_change(
    recorded: FileStamp | None, path: str | os.PathLike
) -> tuple[str | None, FileStamp | None]:
    """``(why the file at path differs from recorded, its stamp now)``; ``why`` is
    ``None`` when size and time match. Nothing recorded (a catalog written before the
    stamps) counts as a change, so the file is re-hashed once and its stamp recorded."""
    try:
        now = FileStamp.of(path)
    except OSError as exc:
        return f"cannot stat the file ({exc.strerror or exc})", None
    if recorded is None:
        return "no size and modification time recorded for it", now
    why = []
    if now.size != recorded.size:
        why.append(f"its size is {now.size} bytes, {recorded.size} when written")
    if now.mtime_ns != recorded.mtime_ns:
        why.append("its modification time differs from the one when written")
    return ("; ".join(why) or None), now
