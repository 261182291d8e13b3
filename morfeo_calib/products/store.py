"""The product store: a directory of product files and the catalog that indexes them.

Layout::

    <root>/products/<product>/<key>.h5   one file per product instance (hdf5io)
    <root>/catalog.json                  key → CatalogEntry, rewritten atomically
    <root>/catalog.lock                  fcntl.flock'ed around every catalog update
    <root>/manifests/<config_sha256>.json  per configuration: node → (product, conditions)
                                         → key, recorded by build (:meth:`Store.manifest`)

Consistency. A product file is first written and fsynced under a temporary name, outside
the lock (the heavy part). Then, holding the lock, it is renamed onto its final name and the
catalog is rewritten (temporary file, fsync, ``os.replace``, directory fsync). When a key
is rewritten with data whose checksums differ from the catalogued ones, its entry is first
dropped from the catalog, then the file replaced, then the new entry added: a process
killed at any point leaves every catalogued product matching its file, and at worst a
complete file the catalog does not list yet (:meth:`Store.orphans`; the next write of that
key lists it again) or a stale temporary removed by :meth:`Store.clean_stale_tmp`.

Readers take no lock: the catalog and the product files only ever change by atomic rename.
``fcntl.flock`` and the pid in temporary names assume the store lives on a local file
system and is written from one host.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import multiprocessing
import os
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TypedDict

import numpy as np

from morfeo_calib.errors import ProductIntegrityError, ProductNotFoundError, StoreIOError
from morfeo_calib.products.canonical import canonical_json
from morfeo_calib.products.file_limits import check_file_size_limit
from morfeo_calib.products.file_stamp import FileStamp, stamp_change
from morfeo_calib.products.hdf5io import (
    BLOCK_BYTES,
    HEADER_ATTR,
    TMP_RE,
    VerifyProblem,
    corrupt_is_integrity,
    dataset_names,
    fsync_path,
    inspect_file,
    open_h5,
    read_product,
    read_root_attributes,
    stage_product,
    tmp_path_for,
    verify_file,
)
from morfeo_calib.products.product import Product, normalise_json

CATALOG_FORMAT = "morfeo_calib.catalog"
CATALOG_VERSION = 1
MANIFEST_FORMAT = "morfeo_calib.manifest"
MANIFEST_VERSION = 1
_MAX_NODES_LISTED = 50

__all__ = [
    "CatalogEntry",
    "DatasetDiff",
    "Store",
    "VerifyProblem",
    "diff",
]


@dataclass(frozen=True)
class CatalogEntry:
    """What the catalog records about one product file.

    ``path`` is relative to the store root (POSIX separators); ``datasets`` maps each
    dataset name to its sha256 at the time of writing, ``header_sha256`` is the file's
    header checksum (:func:`~morfeo_calib.products.hdf5io.header_digest`; empty in
    entries written before it existed, which then fail verification). ``file_size``
    [bytes] and ``file_mtime_ns`` [ns] are the file's stamp once written
    (:mod:`~morfeo_calib.products.file_stamp`; ``None`` in older entries).
    """

    key: str
    product: str
    schema_version: int
    path: str
    conditions: dict
    inputs: dict
    created_utc: str
    config_sha256: str
    datasets: dict
    header_sha256: str = ""
    file_size: int | None = None
    file_mtime_ns: int | None = None

    def to_json(self) -> dict:
        return asdict(self)

    @property
    def stamp(self) -> FileStamp | None:
        """The file's recorded size and modification time (``None`` when not recorded)."""
        if self.file_size is None or self.file_mtime_ns is None:
            return None
        return FileStamp(self.file_size, self.file_mtime_ns)

    @classmethod
    def from_json(cls, doc: Mapping) -> CatalogEntry:
        return cls(
            key=str(doc["key"]),
            product=str(doc["product"]),
            schema_version=int(doc["schema_version"]),
            path=str(doc["path"]),
            conditions=dict(doc["conditions"]),
            inputs=dict(doc["inputs"]),
            created_utc=str(doc["created_utc"]),
            config_sha256=str(doc["config_sha256"]),
            datasets={str(k): str(v) for k, v in dict(doc["datasets"]).items()},
            header_sha256=str(doc.get("header_sha256", "")),
            file_size=_opt_int(doc.get("file_size")),
            file_mtime_ns=_opt_int(doc.get("file_mtime_ns")),
        )


def _opt_int(x) -> int | None:
    if x is None:
        return None
    if not isinstance(x, int) or isinstance(x, bool):
        raise ValueError(f"a file stamp must be an integer (got {x!r})")
    return x


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Store:
    """A product store rooted at ``root`` (created unless ``create`` is false).

    Opening a store removes temporary files left by dead writers (:meth:`clean_stale_tmp`).
    """

    CATALOG = "catalog.json"
    LOCK = "catalog.lock"
    PRODUCTS = "products"
    MANIFESTS = "manifests"

    def __init__(self, root: str | os.PathLike, *, create: bool = True):
        self.root = Path(root)
        if self.root.exists() and not self.root.is_dir():
            raise ProductNotFoundError(f"{self.root}: not a directory, cannot be a product store")
        if not self.root.is_dir():
            if not create:
                raise ProductNotFoundError(f"{self.root}: no product store here")
            self.root.mkdir(parents=True, exist_ok=True)  # another process may race us
        if create:
            (self.root / self.PRODUCTS).mkdir(exist_ok=True)
            if not self.catalog_path.exists():
                self._init_catalog()
        self.clean_stale_tmp()

    def _init_catalog(self) -> None:
        """Write an empty catalog into a new store (one holding no product file), so that
        a store whose catalog is lost is told apart from an empty one."""
        with self._locked():
            if self.catalog_path.exists() or any((self.root / self.PRODUCTS).glob("*/*.h5")):
                return
            self._save_catalog({})

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    # ------------------------------------------------------------------ paths and catalog

    @property
    def catalog_path(self) -> Path:
        return self.root / self.CATALOG

    def path_for(self, product: str, key: str) -> Path:
        """Final path of a product file: ``<root>/products/<product>/<key>.h5``."""
        return self.root / self.PRODUCTS / product / f"{key}.h5"

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        with open(self.root / self.LOCK, "a+b") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)

    def _load_catalog(self) -> dict[str, CatalogEntry]:
        path = self.catalog_path
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            files = list((self.root / self.PRODUCTS).glob("*/*.h5"))
            if files:
                raise ProductIntegrityError(
                    f"{path}: the catalog is missing but {len(files)} product file"
                    f"{'s' * (len(files) != 1)} are in {self.root / self.PRODUCTS}"
                ) from None
            raise ProductIntegrityError(
                f"{self.root}: not a product store (no {self.CATALOG}); run build"
            ) from None
        except IsADirectoryError:
            raise ProductIntegrityError(f"{path}: the catalog is a directory") from None
        except UnicodeDecodeError as exc:
            raise ProductIntegrityError(f"{path}: unreadable catalog (not UTF-8: {exc})") from None
        try:
            doc = json.loads(text)
            if not isinstance(doc, dict):
                raise ValueError(f"not a JSON object but {type(doc).__name__}")
            if doc.get("format") != CATALOG_FORMAT:
                raise ValueError(f"format is {doc.get('format')!r}, not {CATALOG_FORMAT!r}")
            if int(doc.get("version", 0)) > CATALOG_VERSION:
                raise ValueError(
                    f"catalog version {doc['version']} is newer than {CATALOG_VERSION}"
                )
            entries = {k: CatalogEntry.from_json(v) for k, v in doc["entries"].items()}
            bad = [k for k, e in entries.items() if e.key != k]
            if bad:
                raise ValueError(f"entry {bad[0]!r} records key {entries[bad[0]].key!r}")
            return entries
        except (ValueError, KeyError, TypeError, AttributeError, RecursionError) as exc:
            raise ProductIntegrityError(f"{path}: unreadable catalog ({exc})") from None

    def _save_catalog(self, entries: Mapping[str, CatalogEntry]) -> None:
        doc = {
            "format": CATALOG_FORMAT,
            "version": CATALOG_VERSION,
            "entries": {k: entries[k].to_json() for k in sorted(entries)},
        }
        _write_json_atomically(self.catalog_path, doc, "catalog", sort_keys=True)
        fsync_path(self.root)

    # ------------------------------------------------------------------ writing

    def write(self, product: Product) -> Path:
        """Write ``product`` atomically and list it in the catalog; returns its path.

        Writing an existing key replaces its file and entry (idempotent). A key already
        used by another product type is refused (``ValueError``).
        """
        final = self.path_for(product.product, product.key)
        old = self._load_catalog().get(product.key)
        if old is not None and old.product != product.product:
            raise ValueError(
                f"key {product.key} is already used by a {old.product!r} product in {self.root}"
            )
        staged = stage_product(product, final)
        try:
            with self._locked():
                entries = self._load_catalog()
                old = entries.get(product.key)
                if old is not None and old.product != product.product:
                    raise ValueError(
                        f"key {product.key} is already used by a {old.product!r} product "
                        f"in {self.root}"
                    )
                if old is not None and old.datasets != staged.checksums:
                    # New content under an old key: unlist it before the file changes.
                    del entries[product.key]
                    self._save_catalog(entries)
                written = staged.commit()
                stamp = FileStamp.of(final)
                a = written.attrs
                entries[product.key] = CatalogEntry(
                    key=product.key,
                    product=product.product,
                    schema_version=a["schema_version"],
                    path=final.relative_to(self.root).as_posix(),
                    conditions=product.conditions,
                    inputs=product.inputs,
                    created_utc=a["created_utc"],
                    config_sha256=product.config_sha256,
                    datasets=dict(written.checksums),
                    header_sha256=a[HEADER_ATTR],
                    file_size=stamp.size,
                    file_mtime_ns=stamp.mtime_ns,
                )
                self._save_catalog(entries)
        finally:
            staged.discard()
        return final

    # ------------------------------------------------------------------ reading

    def entries(self, product: str | None = None) -> list[CatalogEntry]:
        """Catalog entries (of one product type if given), by product, creation time, key."""
        out = [e for e in self._load_catalog().values() if product in (None, e.product)]
        return sorted(out, key=lambda e: (e.product, e.created_utc, e.key))

    def entry(self, key: str) -> CatalogEntry:
        """The catalog entry of ``key`` (ProductNotFoundError when absent)."""
        e = self._load_catalog().get(key)
        if e is None:
            raise ProductNotFoundError(f"no product with key {key} in store {self.root}")
        return e

    def resolve(self, key_or_prefix: str) -> CatalogEntry:
        """The entry whose key is, or uniquely starts with, ``key_or_prefix``."""
        catalog = self._load_catalog()
        if key_or_prefix in catalog:
            return catalog[key_or_prefix]
        hits = sorted(k for k in catalog if k.startswith(key_or_prefix)) if key_or_prefix else []
        if len(hits) == 1:
            return catalog[hits[0]]
        if not hits:
            raise ProductNotFoundError(f"no product with key {key_or_prefix} in store {self.root}")
        raise ProductNotFoundError(
            f"key prefix {key_or_prefix} is ambiguous in store {self.root}: "
            + ", ".join(hits[:10])
            + (" …" if len(hits) > 10 else "")
        )

    def has(self, key: str) -> bool:
        """Whether ``key`` is catalogued and its file exists."""
        e = self._load_catalog().get(key)
        return e is not None and (self.root / e.path).is_file()

    def read(self, key: str, verify: bool = True, only: Iterable[str] | None = None) -> Product:
        """Read the product ``key``; ``verify`` recomputes every dataset checksum it reads,
        ``only`` reads just those datasets (the header and catalog checks are whole).

        Besides :func:`~morfeo_calib.products.hdf5io.read_product`'s checks, the file must
        be the one the catalog describes (same type and key, same dataset checksums).
        """
        e = self.entry(key)
        path = self.root / e.path
        if not path.is_file():
            raise ProductIntegrityError(f"{path}: listed in the catalog but missing")
        info = inspect_file(path)
        problems = self._catalog_mismatches(e, info)
        if problems:
            raise ProductIntegrityError(f"{path}: " + "; ".join(problems))
        return read_product(path, verify=verify, only=only)

    #: Fields a catalog entry shares with its file's root attributes (provenance).
    _SHARED = ("product", "key", "schema_version", "created_utc", "config_sha256")

    @classmethod
    def _catalog_mismatches(cls, e: CatalogEntry, info: dict) -> list[str]:
        """How the file (``inspect_file``'s ``info``) differs from its catalog entry."""
        attrs = info["attributes"]
        out = []
        for field_name in cls._SHARED:
            if attrs.get(field_name) != getattr(e, field_name):
                out.append(
                    f"file {field_name} {attrs.get(field_name)!r} differs from the catalog's "
                    f"{getattr(e, field_name)!r}"
                )
        for field_name in ("conditions", "inputs"):
            have, want = attrs.get(field_name), getattr(e, field_name)
            if canonical_json(have) != canonical_json(want):
                out.append(
                    f"file {field_name} {canonical_json(have)} differ from the catalog's "
                    f"{canonical_json(want)}"
                )
        if attrs.get(HEADER_ATTR) != e.header_sha256:
            out.append("header checksum differs from the catalog's")
        if e.path != f"{cls.PRODUCTS}/{e.product}/{e.key}.h5":
            out.append(f"catalogued path {e.path!r} is not the product's own path")
        recorded = {d["name"]: d["sha256"] for d in info["datasets"]}
        for name in sorted(set(recorded) | set(e.datasets)):
            if name not in recorded:
                out.append(f"dataset {name!r} is in the catalog but not in the file")
            elif name not in e.datasets:
                out.append(f"dataset {name!r} is in the file but not in the catalog")
            elif recorded[name] != e.datasets[name]:
                out.append(f"dataset {name!r}: sha256 differs from the catalog's")
        return out

    def check(self, key: str, full: bool = False) -> list[VerifyProblem]:
        """Whether the cached product ``key`` can be trusted (empty list when it can).

        Cheap by default: the file has the size and modification time recorded when it
        was written, it opens, its header checksum (root attributes, dataset names,
        shapes and attributes) matches the file and the catalog, and the catalog entry
        matches the file — no payload is read. A file whose size or time changed (or
        has none recorded) is re-hashed whole, as with ``full`` (:meth:`verify`); the
        reason is then the first problem reported when it fails.
        """
        if full:
            return self.verify([key])
        e = self._load_catalog().get(key)
        if e is None:
            return [VerifyProblem(str(self.root), None, f"key {key} is not in the catalog", key)]
        path = self.root / e.path
        if not path.is_file():
            return [VerifyProblem(str(path), None, "listed in the catalog but missing", key)]
        changed, _ = stamp_change(e.stamp, path)
        if changed is not None:
            problems = self.verify([key])
            why = VerifyProblem(str(path), None, f"the file changed since written: {changed}", key)
            return [why, *problems] if problems else []
        try:
            info = inspect_file(path)
        except (ProductIntegrityError, ProductNotFoundError) as exc:
            return [VerifyProblem(str(path), None, str(exc).removeprefix(f"{path}: "), key)]
        msgs = info["notes"] + self._catalog_mismatches(e, info)
        return [VerifyProblem(str(path), None, m, key) for m in msgs]

    # ------------------------------------------------------------------ lookup

    def lookup(
        self,
        product: str,
        conditions: Mapping,
        tolerances: Mapping[str, float] | None = None,
    ) -> CatalogEntry:
        """The catalogued ``product`` whose conditions match ``conditions``.

        A candidate must have exactly the requested condition names. Non-numeric
        conditions (strings, booleans, lists, ``None`` …) must be equal; a numeric one
        (``elevation_deg``) must lie within ``tolerances[name]`` of the request (default 0:
        exact). Among matches the nearest wins — the smallest sum of
        (difference / tolerance)² — ties going to the smaller condition values, then the
        smaller key. Otherwise ProductNotFoundError lists the available nodes.
        """
        want = normalise_json(dict(conditions), "conditions")
        tol = {str(k): float(v) for k, v in (tolerances or {}).items()}
        for name, t in tol.items():
            if name not in want or not _is_number(want[name]):
                raise ValueError(f"tolerance given for {name!r}, not a numeric condition asked for")
            if not (math.isfinite(t) and t >= 0):
                raise ValueError(f"tolerance for {name!r} must be finite and >= 0, got {t}")
        candidates = [e for e in self.entries(product) if (self.root / e.path).is_file()]
        scored = []
        for e in candidates:
            score = _match_score(e.conditions, want, tol)
            if score is not None:
                numeric = tuple(float(e.conditions[k]) for k in sorted(want) if _is_number(want[k]))
                scored.append((score, numeric, e.key, e))
        if scored:
            return min(scored, key=lambda s: s[:3])[3]
        asked = canonical_json(want)
        within = f" within tolerances {canonical_json(tol)}" if tol else " (exact match)"
        if not candidates:
            present = sorted({e.product for e in self.entries()})
            raise ProductNotFoundError(
                f"no {product!r} product in store {self.root} for conditions {asked}; "
                f"product types present: {', '.join(present) or 'none'}"
            )
        nodes = sorted({canonical_json(e.conditions) for e in candidates})
        listed = "\n  ".join(nodes[:_MAX_NODES_LISTED])
        more = (
            f"\n  … and {len(nodes) - _MAX_NODES_LISTED} more"
            if (len(nodes) > _MAX_NODES_LISTED)
            else ""
        )
        raise ProductNotFoundError(
            f"no {product!r} product in store {self.root} matches conditions {asked}{within}; "
            f"available nodes ({len(nodes)}):\n  {listed}{more}"
        )

    # ------------------------------------------------------------------ manifests

    def manifest_path(self, config_sha256: str) -> Path:
        """``<root>/manifests/<config_sha256>.json``: what builds of that configuration made."""
        if not re.fullmatch(r"[0-9a-f]{64}", config_sha256):
            raise ValueError(f"not a configuration SHA-256: {config_sha256!r}")
        return self.root / self.MANIFESTS / f"{config_sha256}.json"

    def _load_manifest(self, config_sha256: str) -> dict[str, dict[str, str]]:
        """node (canonical JSON) → {canonical JSON ``[product, conditions]`` → key}."""
        path = self.manifest_path(config_sha256)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return {}
        except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise ProductIntegrityError(f"{path}: unreadable manifest ({exc})") from None
        try:
            if doc.get("format") != MANIFEST_FORMAT or doc.get("config_sha256") != config_sha256:
                raise ValueError("not the manifest of this configuration")
            return {
                str(node): {str(k): str(v) for k, v in dict(products).items()}
                for node, products in dict(doc["nodes"]).items()
            }
        except (AttributeError, KeyError, TypeError, ValueError) as exc:
            raise ProductIntegrityError(f"{path}: malformed manifest ({exc})") from None

    def record_manifest(
        self, config_sha256: str, node: Mapping, products: Iterable[tuple[str, Mapping, str]]
    ) -> None:
        """Record that a build of the configuration ``config_sha256`` at condition ``node``
        (``{"elevation_deg": 60.0}``) made each ``(product type, conditions, key)``.

        Merged with what earlier builds recorded (a later build of the same product and
        conditions replaces the key); written atomically under the catalog lock.
        """
        tag = canonical_json(normalise_json(dict(node), "node"))
        new = {
            canonical_json([prod, normalise_json(dict(conds), "conditions")]): key
            for prod, conds, key in products
        }
        path = self.manifest_path(config_sha256)
        with self._locked():
            nodes = self._load_manifest(config_sha256)
            nodes[tag] = {**nodes.get(tag, {}), **new}
            doc = {
                "format": MANIFEST_FORMAT,
                "version": MANIFEST_VERSION,
                "config_sha256": config_sha256,
                "nodes": {k: dict(sorted(v.items())) for k, v in sorted(nodes.items())},
            }
            path.parent.mkdir(exist_ok=True)
            _write_json_atomically(path, doc, "manifest")
            fsync_path(path.parent)

    def manifest(self, config_sha256: str, node: Mapping) -> dict[tuple[str, str], str]:
        """What builds of ``config_sha256`` recorded at ``node``:
        ``{(product type, canonical JSON conditions): key}`` (empty when none)."""
        tag = canonical_json(normalise_json(dict(node), "node"))
        out = {}
        for pair, key in self._load_manifest(config_sha256).get(tag, {}).items():
            prod, conds = json.loads(pair)
            out[(prod, canonical_json(conds))] = key
        return out

    # ------------------------------------------------------------------ maintenance

    def verify(self, keys: Iterable[str] | None = None) -> list[VerifyProblem]:
        """Re-check every dataset checksum of the catalogued products (or of ``keys``).

        Reports keys not in the catalog, catalogued files that are missing, unreadable or
        corrupt payloads, checksum mismatches (payloads and header), files that differ
        from their catalog entry (type, key, schema version, creation time, configuration
        hash, conditions, inputs, checksums: provenance) and input keys the catalog does
        not hold. An empty list means everything verified.
        """
        catalog = self._load_catalog()
        wanted = sorted(catalog) if keys is None else list(keys)
        out: list[VerifyProblem] = []
        for key in wanted:
            e = catalog.get(key)
            if e is None:
                out.append(
                    VerifyProblem(str(self.root), None, f"key {key} is not in the catalog", key)
                )
                continue
            path = self.root / e.path
            if not path.is_file():
                out.append(VerifyProblem(str(path), None, "listed in the catalog but missing", key))
                continue
            problems = verify_file(path, key)
            out.extend(problems)
            try:
                info = inspect_file(path)
            except (ProductIntegrityError, ProductNotFoundError) as exc:
                if not problems:
                    out.append(VerifyProblem(str(path), None, str(exc), key))
                continue
            for msg in self._catalog_mismatches(e, info):
                out.append(VerifyProblem(str(path), None, msg, key))
            for name, k in sorted(e.inputs.items()):
                if k not in catalog:
                    out.append(
                        VerifyProblem(
                            str(path), None, f"input {name!r} (key {k}) is not in the catalog", key
                        )
                    )
        if keys is None:
            out.extend(self._manifest_problems(catalog))
        return out

    def _manifest_problems(self, catalog: Mapping[str, CatalogEntry]) -> list[VerifyProblem]:
        out = []
        for path in sorted((self.root / self.MANIFESTS).glob("*.json")):
            try:
                nodes = self._load_manifest(path.stem)
            except (ProductIntegrityError, ValueError) as exc:
                out.append(VerifyProblem(str(path), None, str(exc).removeprefix(f"{path}: ")))
                continue
            for node, products in nodes.items():
                for pair, key in products.items():
                    if key not in catalog:
                        msg = f"{pair} at {node}: key {key} is not in the catalog"
                        out.append(VerifyProblem(str(path), None, msg))
        return out

    def verify_isolated(
        self, keys: Iterable[str] | None = None, timeout_s: float | None = None
    ) -> list[VerifyProblem]:
        """:meth:`verify` in a child process, so that a damaged file cannot hang or crash
        the caller: HDF5 can loop forever on some corrupt heaps (a single flipped bit in
        a root attribute's global-heap entry) or die on others.

        ``timeout_s`` (default: 120 s plus 20 s per GB of product files) bounds the
        whole run; when the child does not answer, each key is verified in a child of
        its own (same bound per file) and a file whose child hangs or dies is reported.
        """
        catalog = self._load_catalog()  # corrupt catalog: ProductIntegrityError, here
        wanted = sorted(catalog) if keys is None else list(keys)

        def budget(ks) -> float:
            if timeout_s is not None:
                return timeout_s
            size = 0
            for k in ks:
                e = catalog.get(k)
                with contextlib.suppress(OSError):
                    size += (self.root / e.path).stat().st_size if e is not None else 0
            return 120.0 + 20.0 * size / 1e9

        result = _run_child(self.root, None if keys is None else wanted, budget(wanted))
        if isinstance(result, list):
            return result
        out: list[VerifyProblem] = []
        for key in wanted:
            one = _run_child(self.root, [key], budget([key]))
            if isinstance(one, list):
                out.extend(one)
            else:
                e = catalog.get(key)
                where = str(self.root / e.path) if e is not None else str(self.root)
                out.append(VerifyProblem(where, None, f"{one}: the file is corrupt", key))
        if keys is None:
            out.extend(self._manifest_problems(catalog))
        return out

    def check_isolated(
        self, keys: Iterable[str], full: bool = False, timeout_s: float = 120.0
    ) -> dict[str, list[VerifyProblem]]:
        """:meth:`check` of each key in a child process (see :meth:`verify_isolated`):
        key → problems; a key whose check hangs or dies is reported as corrupt."""
        keys = list(keys)
        if not keys:
            return {}
        result = _run_child(self.root, keys, timeout_s, full=full)
        if isinstance(result, dict):
            return result
        out = {}
        for key in keys:
            one = _run_child(self.root, [key], timeout_s, full=full)
            if isinstance(one, dict):
                out.update(one)
            else:
                e = self._load_catalog().get(key)
                where = str(self.root / e.path) if e is not None else str(self.root)
                out[key] = [VerifyProblem(where, None, f"{one}: the file is corrupt", key)]
        return out

    def changed_files(self, keys: Iterable[str]) -> dict[str, tuple[str, FileStamp | None]]:
        """Key → (why, stamp now) for each catalogued file of ``keys`` whose size or
        modification time differs from the recorded ones (or has none recorded)."""
        catalog = self._load_catalog()
        out = {}
        for key in keys:
            e = catalog.get(key)
            if e is not None:
                why, now = stamp_change(e.stamp, self.root / e.path)
                if why is not None:
                    out[key] = (why, now)
        return out

    def file_bytes(self, keys: Iterable[str]) -> int:
        """Total size [bytes] of the catalogued files of ``keys`` (those that exist)."""
        catalog = self._load_catalog()
        total = 0
        for key in keys:
            e = catalog.get(key)
            if e is not None:
                with contextlib.suppress(OSError):
                    total += (self.root / e.path).stat().st_size
        return total

    def record_stamps(self, stamps: Mapping[str, FileStamp]) -> list[str]:
        """Record ``stamps`` (key → the stamp a file had when it was verified whole) in
        the catalog, for the files that still have them; returns the keys recorded."""
        done = []
        with self._locked():
            entries = self._load_catalog()
            for key, stamp in stamps.items():
                e = entries.get(key)
                if e is None:
                    continue
                try:
                    if FileStamp.of(self.root / e.path) != stamp:
                        continue  # changed again since it was verified
                except OSError:
                    continue
                entries[key] = replace(e, file_size=stamp.size, file_mtime_ns=stamp.mtime_ns)
                done.append(key)
            if done:
                self._save_catalog(entries)
        return done

    def orphans(self) -> list[Path]:
        """Product files under their final name that the catalog does not list."""
        listed = {self.root / e.path for e in self._load_catalog().values()}
        found = sorted(
            p for p in (self.root / self.PRODUCTS).glob("*/*.h5") if not p.name.startswith(".")
        )
        return [p for p in found if p not in listed]

    def clean_stale_tmp(self) -> list[Path]:
        """Remove ``.<final>.<pid>.tmp`` files whose writing process is dead; returns them."""
        products = self.root / self.PRODUCTS
        dirs = [self.root]
        if products.is_dir():
            dirs += [p for p in products.iterdir() if p.is_dir()]
        removed = []
        for d in dirs:
            for p in d.iterdir():
                m = TMP_RE.match(p.name)
                if m is None or _pid_alive(int(m["pid"])):
                    continue
                with contextlib.suppress(FileNotFoundError, PermissionError):
                    p.unlink()
                    removed.append(p)
        return removed


def _write_json_atomically(path: Path, doc: dict, what: str, sort_keys: bool = False) -> None:
    """Write ``doc`` as JSON to a fsynced temporary renamed onto ``path``; an OS refusal
    (disk full, the file-size limit) leaves ``path`` as it was (:class:`StoreIOError`)."""
    text = json.dumps(doc, indent=1, sort_keys=sort_keys, allow_nan=False) + "\n"
    data = text.encode("utf-8")
    check_file_size_limit(path, len(data), what)
    tmp = tmp_path_for(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise StoreIOError(f"{path}: cannot write the {what} ({exc.strerror or exc})") from None
        raise


def _verify_child(root: str, keys, conn, full=None) -> None:
    try:
        st = Store(root, create=False)
        if full is None:
            conn.send(st.verify(keys))
        else:
            conn.send({k: st.check(k, full=full) for k in keys})
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        conn.send(f"verification failed ({type(exc).__name__}: {exc})")
    finally:
        conn.close()


def _run_child(root: Path, keys, timeout_s: float, full=None):
    """Problems found by a child verifying ``keys`` (all when ``None``; with ``full``
    not ``None``, :meth:`Store.check` of each key), or why it gave none (timed out,
    killed by a signal, failed)."""
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_verify_child, args=(str(root), keys, send, full), daemon=True)
    child.start()
    send.close()
    try:
        if recv.poll(timeout_s):
            try:
                result = recv.recv()
            except EOFError:
                result = None
        else:
            result = f"verification did not finish within {timeout_s:g} s"
    finally:
        if child.is_alive():
            child.kill()
        child.join()
        recv.close()
    if result is None:
        return f"verification died (exit code {child.exitcode})"
    return result


def _match_score(have: Mapping, want: Mapping, tol: Mapping[str, float]) -> float | None:
    if set(have) != set(want):
        return None
    score = 0.0
    for name, w in want.items():
        h = have[name]
        if _is_number(w) and _is_number(h):
            d = abs(float(h) - float(w))
            t = tol.get(name, 0.0)
            if d > t:
                return None
            if t > 0:
                score += (d / t) ** 2
        elif canonical_json(h) != canonical_json(w):
            return None
    return score


# ---------------------------------------------------------------------- diff


@dataclass(frozen=True)
class DatasetDiff:
    """Comparison of one dataset between two product files.

    ``status`` is ``"equal"``, ``"different"``, ``"shape"`` (shapes differ: no numbers),
    ``"only_a"`` or ``"only_b"``. ``max_abs`` is max |a − b| and ``max_rel`` max
    |a − b| / max(|a|, |b|) over the elements (0 where both are 0, so at most 2), both in
    the dataset's units; NaN at the same place in both counts as equal, NaN against a
    number as an infinite difference.
    """

    name: str
    status: str
    shape_a: tuple | None
    shape_b: tuple | None
    dtype_a: str | None
    dtype_b: str | None
    units_a: str | None = None
    units_b: str | None = None
    max_abs: float | None = None
    max_rel: float | None = None

    @property
    def differs(self) -> bool:
        """Whether the dataset differs: in values, shape or presence, or in its dtype or
        units although the values are equal."""
        return (
            self.status != "equal" or self.dtype_a != self.dtype_b or self.units_a != self.units_b
        )


class _Sides(TypedDict):
    """The :class:`DatasetDiff` fields that describe each side of a comparison."""

    shape_a: tuple | None
    shape_b: tuple | None
    dtype_a: str | None
    dtype_b: str | None
    units_a: str | None
    units_b: str | None


def _block_diff(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    if x.dtype.kind == "b":
        x = x.astype(np.int8)
    if y.dtype.kind == "b":
        y = y.astype(np.int8)
    ctype = np.complex128 if "c" in (x.dtype.kind, y.dtype.kind) else np.float64
    x = np.atleast_1d(np.asarray(x, dtype=ctype))
    y = np.atleast_1d(np.asarray(y, dtype=ctype))
    if x.size == 0:
        return 0.0, 0.0
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        d = np.abs(x - y)
        d[x == y] = 0.0
        d[np.isnan(x) & np.isnan(y)] = 0.0
        d[np.isnan(d)] = np.inf
        scale = np.maximum(np.abs(x), np.abs(y))
        rel = d / scale
        rel[d == 0] = 0.0
        rel[np.isnan(rel)] = np.inf
    return float(d.max()), float(rel.max())


def diff(path_a: str | os.PathLike, path_b: str | os.PathLike) -> list[DatasetDiff]:
    """Per-dataset differences between two product files (sorted by dataset name).

    Payloads are compared slab by slab, never loaded whole; a file that is not a product
    or a corrupt payload raises ProductIntegrityError naming the file (and dataset).
    """
    out = []
    with (
        corrupt_is_integrity(f"{path_a} / {path_b}"),
        open_h5(path_a) as fa,
        open_h5(path_b) as fb,
    ):
        read_root_attributes(fa, path_a)  # both must be products (ProductIntegrityError)
        read_root_attributes(fb, path_b)
        names_a, names_b = set(dataset_names(fa)), set(dataset_names(fb))
        for name in sorted(names_a | names_b):
            ha = fa[name] if name in names_a else None
            hb = fb[name] if name in names_b else None
            common: _Sides = {
                "shape_a": tuple(ha.shape) if ha is not None else None,
                "shape_b": tuple(hb.shape) if hb is not None else None,
                "dtype_a": ha.dtype.str if ha is not None else None,
                "dtype_b": hb.dtype.str if hb is not None else None,
                "units_a": _units(ha),
                "units_b": _units(hb),
            }
            if ha is None or hb is None:
                out.append(DatasetDiff(name, "only_a" if hb is None else "only_b", **common))
                continue
            if ha.shape != hb.shape:
                out.append(DatasetDiff(name, "shape", **common))
                continue
            max_abs = max_rel = 0.0
            for xa, xb in _paired_blocks(ha, hb, path_a, path_b, name):
                a, r = _block_diff(xa, xb)
                max_abs, max_rel = max(max_abs, a), max(max_rel, r)
            status = "equal" if max_abs == 0.0 else "different"
            out.append(DatasetDiff(name, status, max_abs=max_abs, max_rel=max_rel, **common))
    return out


def _units(h) -> str | None:
    if h is None:
        return None
    u = h.attrs.get("units")
    return u.decode() if isinstance(u, bytes) else u


def _paired_blocks(ha, hb, path_a, path_b, name) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    slices: list[tuple[()] | slice]
    if ha.ndim == 0 or ha.size == 0:
        slices = [()]
    else:
        row_elems = max(1, ha.size // ha.shape[0])
        rows = max(1, BLOCK_BYTES // (16 * row_elems))
        slices = [slice(s, s + rows) for s in range(0, ha.shape[0], rows)]
    for sl in slices:
        blocks = []
        for h, path in ((ha, path_a), (hb, path_b)):
            try:
                blocks.append(np.asarray(h[sl]))
            except (OSError, RuntimeError, ValueError) as exc:
                raise ProductIntegrityError(
                    f"{path}: dataset {name!r}: payload unreadable, the file is corrupt ({exc})"
                ) from None
        yield blocks[0], blocks[1]
