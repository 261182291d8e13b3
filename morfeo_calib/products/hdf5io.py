"""One product ↔ one HDF5 file: atomic writing, checked reading, verification.

File layout (also described by :func:`~morfeo_calib.products.registry.products_schema`):

* root attributes ``product``, ``schema_version``, ``key``, ``created_utc`` (ISO 8601,
  UTC), ``software_version``, ``conventions_version``, ``git_sha`` (only when the writing
  source tree is a git checkout), ``config_sha256``, and the JSON strings ``config_slice``
  (canonical JSON), ``inputs``, ``conditions``, ``metadata``;
* ``header_sha256``: SHA-256 of everything a reader takes from the file besides the
  payloads (:func:`header_digest`: every other root attribute as decoded, and per dataset
  its name, shape, ``units``, ``dims``, ``dtype`` and ``sha256``). With the datasets'
  ``sha256`` it puts every consumed byte under a checksum: a changed attribute, a renamed,
  reshaped or vanished dataset, fails the header check, a changed payload its ``sha256``;
* one HDF5 dataset per product dataset (``/`` in a name makes nested groups), with the
  attributes ``units``, ``dims`` (JSON list), ``dtype`` (little-endian numpy dtype string)
  and ``sha256`` (hex SHA-256 of the C-contiguous little-endian array bytes). Equal arrays
  give equal ``sha256`` whatever the byte order or memory layout they were built in, so
  rebuilding a product gives the same dataset checksums (the file bytes differ through
  ``created_utc``).

Atomicity. A product is written to ``.<final>.<pid>.tmp`` in the directory of the final
file, closed, fsynced, then ``os.replace``\\ d onto the final name and the directory is
fsynced. The fsync comes after closing because HDF5 writes its superblock and metadata at
close. A process killed at any point leaves either the previous final file or the new one,
plus at worst a stale temporary that :meth:`~morfeo_calib.products.store.Store.
clean_stale_tmp` removes once its pid is dead.

Integrity. Non-empty datasets of rank ≥ 1 carry the Fletcher32 filter (HDF5 then refuses to
return a chunk whose checksum does not match); 0-d and empty datasets cannot be filtered
and are stored contiguous. ``verify=True`` additionally recomputes every ``sha256``.

Chunking. HDF5 filters need chunked storage, and a chunk must stay under 4 GiB — the
full-scale D (5.5 GB) cannot be one chunk. Chunks are slabs of whole trailing axes of about
:data:`CHUNK_TARGET_BYTES` (4 MiB), so each chunk is a contiguous piece of the C-ordered
array. No compression: calibration matrices are dense floats that barely compress, and
compression slows both directions. Measured on the 2-core development machine, 512 MiB
float32 array (16384 × 8192), write includes the fsync, read is ``ds[()]`` from page cache:

=====================================  ===============  ============
layout                                 write [MiB/s]    read [MiB/s]
=====================================  ===============  ============
contiguous, no checksum                1690–1710        3390–3530
chunks 1 MiB + Fletcher32              810–940          1610
chunks 4 MiB + Fletcher32 (chosen)     760–770          1570–1580
chunks 4 MiB, no filter                1240–1400        2440–3060
chunks 16 MiB + Fletcher32             315–365          1000–1600
chunks 64 MiB + Fletcher32             425–430          650–730
single 512 MiB chunk + Fletcher32      380–415          440–690
=====================================  ===============  ============

Fletcher32 halves raw throughput; 1–4 MiB chunks are the fastest filtered layout (larger
chunks exceed the CPU caches and HDF5's 1 MiB chunk cache) and 4 MiB keeps the chunk index
of a 5.5 GB matrix at ~1400 entries. SHA-256 runs at 1.0–1.3 GB/s on the same machine, so a
verified read of the full-scale D takes ~10 s.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import h5py
import numpy as np

import morfeo_calib
from morfeo_calib.errors import ProductIntegrityError, ProductNotFoundError, StoreIOError
from morfeo_calib.products import registry
from morfeo_calib.products.canonical import canonical_json
from morfeo_calib.products.file_limits import check_file_size_limit, file_size_bound
from morfeo_calib.products.product import Dataset, Product, canonical_dtype

#: Target size of one HDF5 chunk (see the measurements in the module docstring).
CHUNK_TARGET_BYTES = 4 * 2**20
#: Size of the slabs read when hashing or comparing a dataset without loading it whole.
BLOCK_BYTES = 64 * 2**20

#: Name of a temporary file: ``.<final>.<pid>.tmp``.
TMP_RE = re.compile(r"^\.(?P<final>.+)\.(?P<pid>\d+)\.tmp$")

_ROOT_STR = ("product", "key", "created_utc", "software_version", "conventions_version")
_ROOT_JSON = ("config_slice", "inputs", "conditions", "metadata")
_DATASET_ATTRS = ("units", "dims", "dtype", "sha256")
#: Root attribute holding :func:`header_digest`.
HEADER_ATTR = "header_sha256"
#: h5py raises many exception types on a damaged file (object headers, B-trees, heaps):
#: each of them, met while reading a product, is an integrity error of that file.
_H5_ERRORS = (OSError, RuntimeError, KeyError, TypeError, ValueError, IndexError, SystemError)


@dataclass(frozen=True)
class VerifyProblem:
    """One integrity problem: the file, the dataset (``None`` for the whole file), what."""

    path: str
    dataset: str | None
    message: str
    key: str | None = None

    def format(self) -> str:
        where = f"{self.path}: dataset {self.dataset!r}" if self.dataset else self.path
        return f"{where}: {self.message}"


@dataclass(frozen=True)
class ProductFile:
    """A product file as written: its path, decoded root attributes, dataset checksums."""

    path: Path
    attrs: dict
    checksums: dict[str, str] = field(default_factory=dict)


# --------------------------------------------------------------------------- helpers


def chunk_shape(
    shape: tuple[int, ...], itemsize: int, target: int | None = None
) -> tuple[int, ...] | None:
    """Chunk shape for a dataset: whole trailing axes up to ``target`` bytes
    (default :data:`CHUNK_TARGET_BYTES`).

    Walking from the last axis, an axis is taken whole while the chunk stays within
    ``target``; the first axis that does not fit gets as many indices as fit (at least
    one) and the axes before it get one. ``None`` for 0-d and empty arrays (stored
    contiguous, unfiltered).
    """
    if len(shape) == 0 or 0 in shape:
        return None
    target = CHUNK_TARGET_BYTES if target is None else target
    chunk = [1] * len(shape)
    inner = itemsize
    for axis in range(len(shape) - 1, -1, -1):
        if inner * shape[axis] <= target:
            chunk[axis] = shape[axis]
            inner *= shape[axis]
        else:
            chunk[axis] = max(1, min(shape[axis], target // inner))
            break
    return tuple(chunk)


def canonical_array(data: np.ndarray) -> np.ndarray:
    """``data`` as a C-contiguous little-endian array (a view when it already is one)."""
    arr = np.asarray(data, dtype=canonical_dtype(data.dtype))
    # not np.ascontiguousarray: it turns 0-d arrays into 1-d ones
    return arr if arr.flags.c_contiguous else arr.copy(order="C")


def array_sha256(data: np.ndarray) -> str:
    """Hex SHA-256 of the C-contiguous little-endian bytes of ``data``."""
    arr = canonical_array(np.asarray(data))
    return hashlib.sha256(arr.reshape(-1).view(np.uint8).data).hexdigest()


def header_digest(attrs: dict, datasets: dict[str, dict]) -> str:
    """SHA-256 of what a reader takes from a product file besides the payloads.

    ``attrs``: the decoded root attributes (``HEADER_ATTR`` itself is left out);
    ``datasets``: name → ``{"shape", "units", "dims", "dtype", "sha256"}``. Hashed as
    canonical JSON, so it is the same for equal decoded values whatever their encoding.
    """
    doc = {
        "attributes": {k: v for k, v in attrs.items() if k != HEADER_ATTR},
        "datasets": {
            name: {
                "shape": [int(n) for n in m["shape"]],
                "units": m["units"],
                "dims": list(m["dims"]),
                "dtype": np.dtype(m["dtype"]).str,
                "sha256": m["sha256"],
            }
            for name, m in datasets.items()
        },
    }
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()


def header_problem(attrs: dict, datasets: dict[str, dict]) -> str | None:
    """Why the recorded ``header_sha256`` does not match the file (``None`` when it does)."""
    recorded = attrs.get(HEADER_ATTR)
    if recorded is None:
        return (
            f"no header checksum (root attribute {HEADER_ATTR!r}; written by an older "
            "morfeo_calib): rebuild the product"
        )
    actual = header_digest(attrs, datasets)
    if actual != recorded:
        return (
            f"attributes or dataset layout changed since writing: header checksum mismatch "
            f"(recorded {recorded[:16]}…, file gives {actual[:16]}…)"
        )
    return None


@functools.lru_cache(maxsize=1)
def git_sha() -> str | None:
    """Commit of the source tree morfeo_calib runs from, or ``None`` when not a git checkout."""
    src = Path(morfeo_calib.__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=src,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    sha = out.stdout.strip()
    if out.returncode != 0 or not re.fullmatch(r"[0-9a-f]{40}([0-9a-f]{24})?", sha):
        return None
    return sha


def tmp_path_for(final: str | os.PathLike, pid: int | None = None) -> Path:
    """Temporary name ``.<final>.<pid>.tmp`` next to ``final``."""
    final = Path(final)
    return final.with_name(f".{final.name}.{os.getpid() if pid is None else pid}.tmp")


def fsync_path(path: str | os.PathLike) -> None:
    """fsync a file, or a directory (so a rename into it is durable)."""
    flags = os.O_RDONLY | (os.O_DIRECTORY if Path(path).is_dir() else 0)
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _utc_now() -> str:
    """ISO 8601 UTC time with a ``Z`` designator, microseconds (``2026-12-25T12:00:00.000000Z``;
    sorts as text in time order)."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


# Temporary paths being written by this process: two threads staging the same final
# name would share ``.<final>.<pid>.tmp``, so the second waits for the first.
_inflight: set[Path] = set()
_inflight_cv = threading.Condition()


def _claim(tmp: Path) -> None:
    with _inflight_cv:
        while tmp in _inflight:
            _inflight_cv.wait()
        _inflight.add(tmp)


def _release(tmp: Path) -> None:
    with _inflight_cv:
        _inflight.discard(tmp)
        _inflight_cv.notify_all()


# --------------------------------------------------------------------------- writing


class StagedWrite:
    """A product fully written and fsynced under its temporary name, not yet visible.

    :meth:`commit` renames it onto the final name (atomically) and fsyncs the directory;
    :meth:`discard` removes it. Exactly one of them must be called; the
    :class:`~morfeo_calib.products.store.Store` commits while holding its catalog lock so
    that the file on disk and the catalog entry always change together.
    """

    def __init__(self, tmp: Path, final: Path, attrs: dict, checksums: dict[str, str]):
        self.tmp = tmp
        self.final = final
        self.attrs = attrs
        self.checksums = checksums
        self._done = False

    def commit(self) -> ProductFile:
        if self._done:
            raise RuntimeError(f"{self.final}: staged write already committed or discarded")
        try:
            os.replace(self.tmp, self.final)
            fsync_path(self.final.parent)
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise
        finally:
            self._done = True
            _release(self.tmp)
        return ProductFile(self.final, self.attrs, self.checksums)

    def discard(self) -> None:
        if self._done:
            return
        self._done = True
        try:
            self.tmp.unlink(missing_ok=True)
        finally:
            _release(self.tmp)


def root_attributes(product: Product, schema_version: int) -> dict:
    """Root attributes for ``product`` (JSON fields still as Python objects)."""
    attrs = {
        "product": product.product,
        "schema_version": int(schema_version),
        "key": product.key,
        "created_utc": _utc_now(),
        "software_version": morfeo_calib.__version__,
        "conventions_version": str(morfeo_calib.CONVENTIONS_VERSION),
        "config_sha256": product.config_sha256,
        "config_slice": product.config_slice,
        "inputs": product.inputs,
        "conditions": product.conditions,
        "metadata": product.metadata,
    }
    sha = git_sha()
    if sha is not None:
        attrs["git_sha"] = sha
    return attrs


def stage_product(product: Product, path: str | os.PathLike) -> StagedWrite:
    """Write ``product`` to the temporary file for ``path`` and fsync it (see StagedWrite).

    The product type must be registered and the product must carry the type's required
    datasets and conditions (``ValueError`` otherwise).
    """
    pt = registry.get(product.product)
    problems = pt.problems(product.datasets, product.conditions)
    if problems:
        raise ValueError(
            f"product {product.product!r} (key {product.key}) is incomplete: " + "; ".join(problems)
        )
    final = Path(path)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StoreIOError(f"{final.parent}: cannot create the product directory ({exc})") from None
    check_free_space(final.parent, sum(ds.data.nbytes for ds in product.datasets.values()))
    tmp = tmp_path_for(final)
    attrs = root_attributes(product, pt.schema_version)
    check_file_size_limit(final, _file_size_bound(product, attrs), "product")
    _quiet_h5py_dealloc()
    checksums: dict[str, str] = {}
    metas: dict[str, dict] = {}
    _claim(tmp)
    try:
        with h5py.File(tmp, "w") as f:
            for name in sorted(product.datasets):
                ds = product.datasets[name]
                arr = canonical_array(ds.data)
                chunks = chunk_shape(arr.shape, arr.itemsize)
                opts = {"chunks": chunks, "fletcher32": True} if chunks else {}
                h = f.create_dataset(name, data=arr, **opts)
                checksums[name] = array_sha256(arr)
                h.attrs["units"] = ds.units
                h.attrs["dims"] = json.dumps(list(ds.dims))
                h.attrs["dtype"] = arr.dtype.str
                h.attrs["sha256"] = checksums[name]
                metas[name] = {
                    "shape": arr.shape,
                    "units": ds.units,
                    "dims": ds.dims,
                    "dtype": arr.dtype,
                    "sha256": checksums[name],
                }
            # the header digest is over the values as they read back (JSON round trip)
            decoded = {
                k: json.loads(canonical_json(v)) if k in _ROOT_JSON else v for k, v in attrs.items()
            }
            attrs[HEADER_ATTR] = header_digest(decoded, metas)
            for name, value in attrs.items():
                f.attrs[name] = canonical_json(value) if name in _ROOT_JSON else value
            f.flush()
        fsync_path(tmp)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        _release(tmp)
        if isinstance(exc, (OSError, RuntimeError)):  # disk full, read-only, I/O error
            first = str(exc).splitlines()[0][:300] if str(exc) else type(exc).__name__
            raise StoreIOError(
                f"{final}: cannot write the product ({first})",
                hdf5_poisoned=isinstance(exc, RuntimeError),
            ) from None
        raise
    return StagedWrite(tmp, final, attrs, checksums)


def _file_size_bound(product: Product, attrs: dict) -> int:
    """:func:`~morfeo_calib.products.file_limits.file_size_bound` of the file that
    :func:`stage_product` writes for ``product`` (root attributes ``attrs``)."""
    shapes = []
    for ds in product.datasets.values():
        itemsize = canonical_dtype(ds.data.dtype).itemsize
        shapes.append((tuple(ds.data.shape), itemsize, chunk_shape(ds.data.shape, itemsize)))
    encoded = [canonical_json(v) if k in _ROOT_JSON else str(v) for k, v in attrs.items()]
    return file_size_bound(shapes, [*encoded, "0" * 64])  # and the header digest


_hook_lock = threading.Lock()


def _quiet_h5py_dealloc() -> None:
    """Drop the "Exception ignored in ObjectID.__dealloc__" tracebacks h5py prints when a
    write fails (disk full): the failure itself is reported once, as StoreIOError.
    Other unraisable exceptions go to the previous hook."""
    with _hook_lock:
        previous = sys.unraisablehook
        if getattr(previous, "_morfeo_h5py_filter", False):
            return

        def hook(unraisable) -> None:
            obj = repr(getattr(unraisable, "object", ""))
            if isinstance(unraisable.exc_value, RuntimeError) and "h5py" in obj:
                return
            previous(unraisable)

        hook._morfeo_h5py_filter = True  # type: ignore[attr-defined]
        sys.unraisablehook = hook


#: Free space kept beyond a product's payload [bytes] (HDF5 metadata, catalog rewrite).
FREE_SPACE_MARGIN = 4 * 2**20


def check_free_space(directory: str | os.PathLike, payload_bytes: int) -> None:
    """Refuse (StoreIOError) to start writing ``payload_bytes`` into ``directory`` when
    its file system has less free space than that plus :data:`FREE_SPACE_MARGIN`, so
    that HDF5 does not meet a full disk half-way through a file."""
    try:
        free = shutil.disk_usage(directory).free
    except OSError:
        return
    need = int(payload_bytes * 1.02) + FREE_SPACE_MARGIN
    if free < need:
        raise StoreIOError(
            f"{directory}: not enough free space to write a product: needs ≈ "
            f"{need / 2**20:.1f} MiB, {free / 2**20:.1f} MiB free"
        )


def write_product(product: Product, path: str | os.PathLike) -> ProductFile:
    """Write ``product`` atomically to ``path`` (replacing any file there)."""
    return stage_product(product, path).commit()


# --------------------------------------------------------------------------- reading


def open_h5(path: str | os.PathLike) -> h5py.File:
    """Open a product file read-only; missing → ProductNotFoundError, unreadable →
    ProductIntegrityError."""
    p = Path(path)
    if not p.is_file():
        raise ProductNotFoundError(f"{p}: no such product file")
    try:
        return h5py.File(p, "r")
    except _H5_ERRORS as exc:
        raise ProductIntegrityError(f"{p}: cannot be opened as HDF5 ({exc})") from None


def _str_attr(value) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, str):
        return value
    raise TypeError(f"expected a string, got {type(value).__name__}")


def read_root_attributes(f: h5py.File, path: str | os.PathLike) -> dict:
    """Decoded root attributes of an open product file (ProductIntegrityError if malformed)."""
    try:
        present = set(f.attrs.keys())
    except _H5_ERRORS as exc:
        raise ProductIntegrityError(f"{path}: cannot read root attributes ({exc})") from None
    missing = [
        a for a in (*_ROOT_STR, "schema_version", "config_sha256", *_ROOT_JSON) if a not in present
    ]
    if missing:
        raise ProductIntegrityError(
            f"{path}: not a morfeo_calib product (missing root attribute"
            f"{'s' * (len(missing) > 1)} {', '.join(missing)})"
        )
    out: dict = {}
    for name in sorted(present):
        value: object
        try:
            raw = f.attrs[name]
            if name == "schema_version":
                value = int(raw)
                if value != raw:
                    raise ValueError(f"not an integer: {raw!r}")
            elif name in _ROOT_JSON:
                value = json.loads(_str_attr(raw))
                if not isinstance(value, dict):
                    raise ValueError(f"not a JSON object: {value!r}")
            else:
                value = _str_attr(raw)
        except (*_H5_ERRORS, UnicodeDecodeError) as exc:
            raise ProductIntegrityError(
                f"{path}: root attribute {name!r} is unreadable ({exc})"
            ) from None
        out[name] = value
    return out


def check_type(attrs: dict, path: str | os.PathLike) -> registry.ProductType:
    """The registered type of a file; unknown type or newer schema → ProductIntegrityError."""
    name = attrs["product"]
    try:
        pt = registry.get(name)
    except ProductIntegrityError as exc:
        raise ProductIntegrityError(f"{path}: {exc}") from None
    version = attrs["schema_version"]
    if version > pt.schema_version:
        raise ProductIntegrityError(
            f"{path}: product type {name!r} has schema version {version}, newer than the "
            f"version {pt.schema_version} this morfeo_calib ({morfeo_calib.__version__}) "
            "reads; upgrade morfeo_calib or rebuild the product"
        )
    return pt


def dataset_names(f: h5py.File) -> list[str]:
    """Names (``/``-separated paths) of every dataset in an open file, sorted."""
    names: list[str] = []

    def visit(name: str, obj) -> None:
        if isinstance(obj, h5py.Dataset):
            names.append(name)

    try:
        f.visititems(visit)
    except _H5_ERRORS as exc:
        raise ProductIntegrityError(
            f"{f.filename}: cannot list datasets, the file is corrupt ({exc})"
        ) from None
    return sorted(names)


def _dataset_attrs(h: h5py.Dataset, path, name: str) -> dict:
    try:
        present = set(h.attrs.keys())
        missing = [a for a in _DATASET_ATTRS if a not in present]
        if missing:
            raise ValueError(f"missing attribute{'s' * (len(missing) > 1)} {', '.join(missing)}")
        dims = json.loads(_str_attr(h.attrs["dims"]))
        if not isinstance(dims, list) or not all(isinstance(d, str) for d in dims):
            raise ValueError(f"dims is not a list of strings: {dims!r}")
        out = {
            "units": _str_attr(h.attrs["units"]),
            "dims": tuple(dims),
            "dtype": np.dtype(_str_attr(h.attrs["dtype"])),
            "sha256": _str_attr(h.attrs["sha256"]),
            "shape": tuple(h.shape),
        }
        if len(dims) != h.ndim:
            raise ValueError(f"dims {dims!r} do not match the {h.ndim}-d shape {h.shape}")
        if canonical_dtype(h.dtype) != out["dtype"]:
            raise ValueError(f"stored dtype {h.dtype} differs from the recorded {out['dtype']}")
    except (*_H5_ERRORS, UnicodeDecodeError) as exc:
        raise ProductIntegrityError(f"{path}: dataset {name!r}: bad attributes ({exc})") from None
    return out


def _read_error(path, name: str, exc: BaseException) -> ProductIntegrityError:
    return ProductIntegrityError(
        f"{path}: dataset {name!r}: payload unreadable, the file is corrupt "
        f"(Fletcher32 checksum or HDF5 structure: {exc})"
    )


def _sha_error(path, name: str, recorded: str, actual: str) -> ProductIntegrityError:
    return ProductIntegrityError(
        f"{path}: dataset {name!r}: sha256 mismatch (recorded {recorded[:16]}…, "
        f"data gives {actual[:16]}…)"
    )


def iter_blocks(h: h5py.Dataset, block_bytes: int | None = None) -> Iterator[np.ndarray]:
    """Yield consecutive slabs along axis 0 (about ``block_bytes`` each, default
    :data:`BLOCK_BYTES`; chunk-aligned when a slab holds several chunks).

    Concatenated in order they are the whole C-ordered array, so hashing the slabs one
    after the other gives the hash of the whole array without loading it.
    """
    block_bytes = BLOCK_BYTES if block_bytes is None else block_bytes
    if h.ndim == 0 or h.size == 0 or h.nbytes <= block_bytes:
        yield h[()]
        return
    row_bytes = max(1, h.nbytes // h.shape[0])
    rows = max(1, block_bytes // row_bytes)
    if h.chunks is not None and rows >= h.chunks[0]:
        rows -= rows % h.chunks[0]
    for start in range(0, h.shape[0], rows):
        yield h[start : start + rows]


def hash_dataset(
    h: h5py.Dataset, path="<file>", name: str = "", block_bytes: int | None = None
) -> str:
    """Recompute the sha256 of an HDF5 dataset slab by slab (ProductIntegrityError on a
    read error, Fletcher32 mismatches included)."""
    digest = hashlib.sha256()
    try:
        for block in iter_blocks(h, block_bytes):
            digest.update(canonical_array(np.asarray(block)).reshape(-1).view(np.uint8).data)
    except _H5_ERRORS as exc:
        raise _read_error(path, name or h.name, exc) from None
    return digest.hexdigest()


def read_product(
    path: str | os.PathLike, verify: bool = True, only: Iterable[str] | None = None
) -> Product:
    """Read one product file (``only``: just those datasets — a product's factors at full
    scale are several GB each; the header is checked whole either way).

    Refuses (ProductIntegrityError, exit code 3, message naming the file) an unknown type,
    a schema version newer than the registered one, malformed attributes, an unreadable
    payload (Fletcher32) and, with ``verify``, any dataset whose data do not hash to its
    recorded ``sha256``. A missing file raises ProductNotFoundError.

    The header checksum (``header_sha256``: root attributes, dataset names, shapes and
    attributes) is always checked, before any payload is read.
    """
    with corrupt_is_integrity(path), open_h5(path) as f:
        attrs = read_root_attributes(f, path)
        pt = check_type(attrs, path)
        datasets: dict[str, Dataset] = {}
        metas: dict[str, dict] = {}
        names = dataset_names(f)
        for name in names:
            try:
                h = f[name]
            except _H5_ERRORS as exc:
                raise _read_error(path, name, exc) from None
            metas[name] = meta = _dataset_attrs(h, path, name)
        problem = header_problem(attrs, metas)
        if problem is not None:
            raise ProductIntegrityError(f"{path}: {problem}")
        wanted = names if only is None else [n for n in names if n in set(only)]
        if only is not None and len(wanted) != len(set(only)):
            missing = sorted(set(only) - set(names))
            raise ProductIntegrityError(f"{path}: no dataset {missing[0]!r} in this product")
        for name in wanted:
            meta = metas[name]
            try:
                data = f[name][()]
            except _H5_ERRORS as exc:
                raise _read_error(path, name, exc) from None
            data = canonical_array(np.asarray(data))
            if verify:
                actual = array_sha256(data)
                if actual != meta["sha256"]:
                    raise _sha_error(path, name, meta["sha256"], actual)
            datasets[name] = Dataset(data, meta["units"], meta["dims"])
    if attrs["schema_version"] == pt.schema_version and only is None:
        problems = pt.problems(datasets, attrs["conditions"])
        if problems:
            raise ProductIntegrityError(f"{path}: " + "; ".join(problems))
    provenance = {
        k: v for k, v in attrs.items() if k not in (*_ROOT_JSON, "product", "key", "config_sha256")
    }
    try:
        return Product(
            product=attrs["product"],
            key=attrs["key"],
            datasets=datasets,
            config_sha256=attrs["config_sha256"],
            config_slice=attrs["config_slice"],
            inputs=attrs["inputs"],
            conditions=attrs["conditions"],
            metadata=attrs["metadata"],
            provenance=provenance,
        )
    except (TypeError, ValueError) as exc:
        raise ProductIntegrityError(f"{path}: malformed product ({exc})") from None


def verify_file(path: str | os.PathLike, key: str | None = None) -> list[VerifyProblem]:
    """Every integrity problem of one file (empty list when intact).

    Checks the root attributes, the type and schema version, each dataset's attributes,
    that each payload reads (Fletcher32) and hashes to its recorded ``sha256``. Unlike
    :func:`read_product` it does not stop at the first problem and never loads a whole
    dataset at once.
    """
    p = str(path)
    try:
        with corrupt_is_integrity(p):
            return _verify_file(p, key)
    except (ProductIntegrityError, ProductNotFoundError) as exc:
        return [VerifyProblem(p, None, _strip_path(exc, p), key)]


def _verify_file(p: str, key: str | None) -> list[VerifyProblem]:
    out: list[VerifyProblem] = []
    with open_h5(p) as f:
        try:
            attrs = read_root_attributes(f, p)
        except ProductIntegrityError as exc:
            return [VerifyProblem(p, None, _strip_path(exc, p), key)]
        pt = None
        try:
            pt = check_type(attrs, p)
        except ProductIntegrityError as exc:
            out.append(VerifyProblem(p, None, _strip_path(exc, p), key))
        try:
            names = dataset_names(f)
        except ProductIntegrityError as exc:
            out.append(VerifyProblem(p, None, _strip_path(exc, p), key))
            return out
        if pt is not None and attrs["schema_version"] == pt.schema_version:
            for msg in pt.problems(names, attrs["conditions"]):
                out.append(VerifyProblem(p, None, msg, key))
        metas: dict[str, dict] = {}
        for name in names:
            try:
                h = f[name]
                metas[name] = meta = _dataset_attrs(h, p, name)
                actual = hash_dataset(h, p, name)
                if actual != meta["sha256"]:
                    raise _sha_error(p, name, meta["sha256"], actual)
            except ProductIntegrityError as exc:
                msg = _strip_path(exc, p).removeprefix(f"dataset {name!r}: ")
                out.append(VerifyProblem(p, name, msg, key))
            except _H5_ERRORS as exc:
                out.append(VerifyProblem(p, name, f"unreadable ({exc})", key))
        if len(metas) == len(names):  # every dataset's attributes decoded
            problem = header_problem(attrs, metas)
            if problem is not None:
                out.append(VerifyProblem(p, None, problem, key))
    return out


@contextlib.contextmanager
def corrupt_is_integrity(path) -> Iterator[None]:
    """Turn any h5py error escaping a read of ``path`` into ProductIntegrityError."""
    try:
        yield
    except _H5_ERRORS as exc:
        raise ProductIntegrityError(f"{path}: the file is corrupt (HDF5: {exc})") from None


def _strip_path(exc: BaseException, path: str) -> str:
    return str(exc).removeprefix(f"{path}: ")


def dataset_checksums(path: str | os.PathLike, recompute: bool = False) -> dict[str, str]:
    """Dataset name → sha256 of a product file: as recorded, or recomputed from the data."""
    out = {}
    with corrupt_is_integrity(path), open_h5(path) as f:
        for name in dataset_names(f):
            try:
                h = f[name]
            except _H5_ERRORS as exc:
                raise _read_error(path, name, exc) from None
            if recompute:
                out[name] = hash_dataset(h, path, name)
            else:
                out[name] = _dataset_attrs(h, path, name)["sha256"]
    return out


def inspect_file(path: str | os.PathLike) -> dict:
    """Root attributes and dataset layout of a file, without reading payloads.

    Returns ``{"attributes": {...}, "datasets": [...], "notes": [...]}``; each dataset is
    a dict with ``name``, ``shape``, ``dtype``, ``units``, ``dims``, ``chunks``,
    ``fletcher32``, ``nbytes`` and ``sha256``. ``notes`` holds type problems (unknown
    type, newer schema) and a header checksum mismatch, which would stop
    :func:`read_product`; a file that cannot be opened
    or whose attributes are malformed raises ProductIntegrityError.
    """
    notes: list[str] = []
    with corrupt_is_integrity(path), open_h5(path) as f:
        attrs = read_root_attributes(f, path)
        try:
            check_type(attrs, path)
        except ProductIntegrityError as exc:
            notes.append(_strip_path(exc, str(path)))
        datasets = []
        metas: dict[str, dict] = {}
        for name in dataset_names(f):
            try:
                h = f[name]
            except _H5_ERRORS as exc:
                raise _read_error(path, name, exc) from None
            metas[name] = meta = _dataset_attrs(h, path, name)
            datasets.append(
                {
                    "name": name,
                    "shape": tuple(h.shape),
                    "dtype": meta["dtype"].str,
                    "units": meta["units"],
                    "dims": meta["dims"],
                    "chunks": h.chunks,
                    "fletcher32": bool(h.fletcher32),
                    "nbytes": int(h.nbytes),
                    "sha256": meta["sha256"],
                }
            )
        problem = header_problem(attrs, metas)
        if problem is not None:
            notes.append(problem)
    return {"attributes": attrs, "datasets": datasets, "notes": notes}
