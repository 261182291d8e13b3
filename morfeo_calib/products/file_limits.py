"""The process's file-size limit (``RLIMIT_FSIZE``, ``ulimit -f``), checked before a
product file is written.

A write past the limit raises ``OSError(EFBIG)`` (CPython ignores ``SIGXFSZ``, which
would otherwise kill the process; the CLI ignores it explicitly), but HDF5 does not
survive one: it crashes (SIGSEGV) flushing the file. So a product whose file may exceed
the limit is refused before HDF5 opens anything (:class:`StoreIOError`, exit 5), from a
bound on the file's size (:func:`file_size_bound`).
"""

from __future__ import annotations

import math
import os
import resource
import signal
from collections.abc import Iterable, Sized

from morfeo_calib.errors import StoreIOError

#: HDF5's fixed cost of a file (superblock, root group, metadata blocks) [bytes].
BASE_BYTES = 128 * 1024
#: Relative slack on the payload (allocation alignment, B-tree node growth).
PAYLOAD_SLACK = 0.01
#: Per dataset: object header, its attributes (units, dims, dtype, sha256) and the
#: groups of its path [bytes].
PER_DATASET_BYTES = 8 * 1024
#: Per chunk: its chunk-index (B-tree) entry and Fletcher-32 checksum [bytes].
PER_CHUNK_BYTES = 128


def ignore_sigxfsz() -> None:
    """Make a write past ``RLIMIT_FSIZE`` raise ``OSError(EFBIG)`` instead of killing the
    process with ``SIGXFSZ`` (CPython's default too)."""
    if hasattr(signal, "SIGXFSZ"):
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


def stored_bytes(shape: tuple[int, ...], itemsize: int, chunks: tuple[int, ...] | None) -> int:
    """Bytes HDF5 allocates for a dataset's payload: edge chunks are stored whole."""
    if chunks is None:
        return math.prod(shape) * itemsize
    n = math.prod(-(-s // c) for s, c in zip(shape, chunks, strict=True))
    return n * math.prod(chunks) * itemsize


def file_size_bound(
    datasets: Iterable[tuple[tuple[int, ...], int, tuple[int, ...] | None]],
    attributes: Iterable[Sized],
) -> int:
    """An upper bound [bytes] on the size of a product file holding ``datasets``
    (``(shape, itemsize, chunks)`` each) and root ``attributes`` (their encoded values:
    JSON text or strings; an attribute is stored once, in dense storage at worst twice
    its length)."""
    total = BASE_BYTES
    for shape, itemsize, chunks in datasets:
        n_chunks = (
            1
            if chunks is None
            else math.prod(-(-s // c) for s, c in zip(shape, chunks, strict=True))
        )
        total += math.ceil(stored_bytes(shape, itemsize, chunks) * (1 + PAYLOAD_SLACK))
        total += PER_DATASET_BYTES
        total += n_chunks * PER_CHUNK_BYTES
    total += sum(2 * len(a) + 256 for a in attributes)
    return total


def file_size_limit() -> int | None:
    """The process's soft ``RLIMIT_FSIZE`` [bytes], ``None`` when unlimited."""
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    return None if soft == resource.RLIM_INFINITY else int(soft)


def check_file_size_limit(path: str | os.PathLike, need_bytes: int, what: str) -> None:
    """Refuse (:class:`StoreIOError`, exit 5) to write ``need_bytes`` into ``path`` when
    the process's file-size limit is lower; ``what`` names the file in the message."""
    limit = file_size_limit()
    if limit is not None and need_bytes > limit:
        raise StoreIOError(
            f"{path}: cannot write the {what}: it may take ≈ {need_bytes / 2**20:.2f} MiB, "
            f"more than this process's file-size limit of {limit / 2**20:.2f} MiB "
            "(RLIMIT_FSIZE, ulimit -f)"
        )
