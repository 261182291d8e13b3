"""Registry of product types: name, schema version, datasets and required conditions.

Every product file names its type and the schema version it was written with. A reader
refuses a type it does not know and a schema version newer than the registered one
(:class:`~morfeo_calib.errors.ProductIntegrityError`, exit code 3); older versions are
read as they are (stages that need a newer layout rebuild them, since the schema version
is part of the product key).

A product type is declared once, next to the stage that writes it: each concept
package's ``stage`` module (``morfeo_calib/<concept>/stage.py``, found by
:func:`morfeo_calib.plugins.stage_modules`) gives its stages a :class:`ProductType` with
its :class:`DatasetSpec` list. The built-in types are those declarations (plus the few
types no stage writes yet, :data:`_NO_STAGE`), registered the first time the registry is
consulted; the stage modules are found by name, so this package imports none of them.
Plugins and tests add more with :func:`register`. :func:`products_schema` describes every
registered type and the file format; ``morfeo-calib config schema`` writes it to
``schemas/products.json``.

``required_datasets`` holds dataset names or shell-style patterns (:mod:`fnmatch`,
case-sensitive; ``*`` also matches ``/``, so ``"blocks/*/D"`` matches
``"blocks/LGSWFS1/M4/D"``): each pattern must match at least one dataset.
``required_conditions`` lists the condition names a product of that type must carry
(``elevation_deg`` …). A type that declares ``datasets`` (:class:`DatasetSpec`: a name
or pattern, its units and dims) requires every spec marked ``required`` (they are added
to ``required_datasets``), refuses a dataset that matches no spec (``closed``, the
default) and checks the units and dims of each dataset against the first spec it
matches. All of it is checked on write, and on read for files of the current schema
version.
"""

from __future__ import annotations

import fnmatch
import importlib
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from morfeo_calib import CONVENTIONS_VERSION
from morfeo_calib.errors import ProductIntegrityError
from morfeo_calib.products.product import TYPE_NAME_RE

#: Version of the on-disk layout (root and dataset attributes), independent of the types.
FILE_FORMAT_VERSION = 2


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset (or family of datasets) of a product type.

    ``pattern``: the dataset name or an :mod:`fnmatch` pattern (``dm/*/*/modal``);
    ``units``: its SI unit string, or a tuple of the allowed ones (a type whose units
    depend on the instance, e.g. LO ``1/rad`` vs Ref ``m/rad``); ``dims``: one name per
    axis (``()`` for a scalar) or ``None`` when the rank varies; ``required``: whether
    every product of the type carries at least one dataset matching it.
    """

    pattern: str
    units: str | tuple[str, ...]
    dims: tuple[str, ...] | None
    description: str = ""
    required: bool = True

    @property
    def allowed_units(self) -> tuple[str, ...]:
        return (self.units,) if isinstance(self.units, str) else tuple(self.units)

    def matches(self, name: str) -> bool:
        return fnmatch.fnmatchcase(name, self.pattern)

    def to_json(self) -> dict:
        return {
            "pattern": self.pattern,
            "units": self.units if isinstance(self.units, str) else list(self.units),
            "dims": None if self.dims is None else list(self.dims),
            "description": self.description,
            "required": self.required,
        }


#: The ways the validation gate judges a product (:class:`GateCoverage`).
GATE_KINDS = ("algebraic", "closed_loop", "not_read_by_rtc")


@dataclass(frozen=True)
class GateCoverage:
    """How the validation gate (:mod:`morfeo_calib.runner.gate`) judges the products of
    a stage (or of a product type that no stage writes).

    ``kinds``: one or both of ``"algebraic"`` (checked against its factors or the
    runner's own model before any loop) and ``"closed_loop"`` (run in the runner's loop
    and judged by its outcome), or ``("not_read_by_rtc",)`` alone for an intermediate the
    real-time computer never loads. ``checks``: :mod:`fnmatch` patterns of the names of
    the gate checks that read it (each such check lists the product's store key in
    :attr:`~morfeo_calib.runner.checks.GateCheck.products`). ``reason``: one sentence —
    against what it is judged, or why the RTC does not read it.
    """

    kinds: tuple[str, ...]
    checks: tuple[str, ...] = ()
    reason: str = ""

    def __post_init__(self) -> None:
        kinds = tuple(self.kinds)
        object.__setattr__(self, "kinds", kinds)
        object.__setattr__(self, "checks", tuple(self.checks))
        unknown = [k for k in kinds if k not in GATE_KINDS]
        if not kinds or unknown:
            raise ValueError(f"GateCoverage.kinds must be taken from {GATE_KINDS}, got {kinds}")
        if "not_read_by_rtc" in kinds and len(kinds) > 1:
            raise ValueError("GateCoverage: 'not_read_by_rtc' excludes the other kinds")
        if not self.reason.strip():
            raise ValueError("GateCoverage.reason must say how, or why not, the gate judges it")
        if self.read_by_rtc and not self.checks:
            raise ValueError("GateCoverage of a product the RTC reads must name its checks")

    @property
    def read_by_rtc(self) -> bool:
        return self.kinds != ("not_read_by_rtc",)

    def judged_by(self, check_name: str) -> bool:
        """Whether a check of this name is one of the declared ones."""
        return any(fnmatch.fnmatchcase(check_name, pat) for pat in self.checks)

    def to_json(self) -> dict:
        return {"kinds": list(self.kinds), "checks": list(self.checks), "reason": self.reason}


#: Check-name patterns of the gate's closed-loop run on the products
#: (:func:`~morfeo_calib.runner.gate.checks_of` and the paired reference's closed-loop
#: ratio): each lists the products the loop applied.
LOOP_CHECKS = (
    "loop_stable_frames",
    "field_*",
    "command_growth",
    "residual_growth",
    "reference_residual_ratio",
)


@dataclass(frozen=True)
class ProductType:
    """A kind of product the pipeline writes (see module docstring for the patterns)."""

    name: str
    schema_version: int
    description: str
    required_datasets: tuple[str, ...] = ()
    required_conditions: tuple[str, ...] = ()
    datasets: tuple[DatasetSpec, ...] = field(default=())
    closed: bool = True
    #: how the gate judges products of this type that no stage writes (a stage's products
    #: are covered by :attr:`~morfeo_calib.pipeline.stage.Stage.gate`)
    gate: GateCoverage | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.schema_version, int) or isinstance(self.schema_version, bool):
            raise TypeError(f"schema_version must be an int, got {self.schema_version!r}")
        if self.schema_version < 1:
            raise ValueError(f"schema_version must be >= 1, got {self.schema_version}")
        specs = tuple(self.datasets)
        required = list(self.required_datasets)
        required += [d.pattern for d in specs if d.required and d.pattern not in required]
        object.__setattr__(self, "datasets", specs)
        object.__setattr__(self, "required_datasets", tuple(required))
        object.__setattr__(self, "required_conditions", tuple(self.required_conditions))

    def spec_for(self, name: str) -> DatasetSpec | None:
        """The first declared :class:`DatasetSpec` matching dataset ``name``."""
        return next((d for d in self.datasets if d.matches(name)), None)

    def problems(
        self, datasets: Iterable[str] | Mapping[str, Any], conditions: Mapping
    ) -> list[str]:
        """What is wrong with a product of these datasets and conditions (empty when none).

        ``datasets`` is either the dataset names or a mapping name → dataset (anything
        with ``units`` and ``dims``); with the mapping, units and dims are checked too.
        """
        names = list(datasets)
        out = []
        for pattern in self.required_datasets:
            if not any(fnmatch.fnmatchcase(n, pattern) for n in names):
                out.append(f"missing required dataset {pattern!r}")
        if self.datasets:
            for n in names:
                spec = self.spec_for(n)
                if spec is None:
                    if self.closed:
                        out.append(
                            f"dataset {n!r} is not declared by product type {self.name!r} "
                            "(declare it in the type's DatasetSpec list)"
                        )
                    continue
                ds = datasets[n] if isinstance(datasets, Mapping) else None
                units = getattr(ds, "units", None)
                if units is not None and units not in spec.allowed_units:
                    out.append(
                        f"dataset {n!r} has units {units!r}, declared "
                        f"{' or '.join(repr(u) for u in spec.allowed_units)}"
                    )
                dims = getattr(ds, "dims", None)
                if dims is not None and spec.dims is not None and tuple(dims) != spec.dims:
                    out.append(f"dataset {n!r} has dims {list(dims)}, declared {list(spec.dims)}")
        for cond in self.required_conditions:
            if cond not in conditions:
                out.append(f"missing required condition {cond!r}")
        return out

    def to_json(self) -> dict:
        out: dict[str, Any] = {
            "schema_version": self.schema_version,
            "description": self.description,
            "required_datasets": list(self.required_datasets),
            "required_conditions": list(self.required_conditions),
        }
        if self.datasets:
            out["datasets"] = [d.to_json() for d in self.datasets]
            out["closed"] = self.closed
        return out


_lock = threading.Lock()
_types: dict[str, ProductType] = {}
_builtin_lock = threading.RLock()
_builtin_loaded = False


def register(pt: ProductType, *, replace: bool = False) -> ProductType:
    """Register ``pt``; registering an identical definition again is a no-op.

    A different definition under an existing name raises ``ValueError`` unless
    ``replace`` is true.
    """
    if not isinstance(pt, ProductType):
        raise TypeError(f"expected a ProductType, got {type(pt).__name__}")
    if not TYPE_NAME_RE.match(pt.name):
        raise ValueError(
            f"invalid product type name {pt.name!r}: lower-case letters, digits and '_', "
            "starting with a letter"
        )
    with _lock:
        old = _types.get(pt.name)
        if old is not None and old != pt and not replace:
            raise ValueError(
                f"product type {pt.name!r} is already registered with a different definition "
                f"(schema version {old.schema_version}); pass replace=True to override"
            )
        _types[pt.name] = pt
    return pt


def unregister(name: str) -> None:
    """Remove a registered type (for tests and plugins); unknown names are ignored."""
    with _lock:
        _types.pop(name, None)


def get(name: str) -> ProductType:
    """The registered type ``name``; unknown → :class:`ProductIntegrityError` (exit 3).

    The built-in declarations are loaded (importing the stage modules) only when ``name``
    is not registered yet, so a process that registered its types does not pay for it."""
    with _lock:
        known = name in _types
    if not known:
        _load_builtin()
    with _lock:
        pt = _types.get(name)
        if pt is None:
            registered = ", ".join(sorted(_types)) or "none"
            raise ProductIntegrityError(f"unknown product type {name!r} (registered: {registered})")
        return pt


def names() -> list[str]:
    """Names of all registered types, sorted."""
    _load_builtin()
    with _lock:
        return sorted(_types)


def products_schema() -> dict:
    """JSON-serialisable description of the product file format and every registered type."""
    _load_builtin()
    with _lock:
        types = {name: _types[name].to_json() for name in sorted(_types)}
    return {
        "$id": "morfeo_calib/products.json",
        "description": (
            "MORFEO calibration products: one HDF5 file per product instance, "
            "<store>/products/<product>/<key>.h5, listed in <store>/catalog.json."
        ),
        "file_format_version": FILE_FORMAT_VERSION,
        "conventions_version": CONVENTIONS_VERSION,
        "root_attributes": {
            "product": "product type name (string)",
            "schema_version": "schema version of that type the file was written with (int)",
            "key": "content-hash key of the instance (string)",
            "created_utc": "ISO 8601 UTC time of writing (string)",
            "software_version": "morfeo_calib version that wrote the file (string)",
            "conventions_version": "conventions version (docs/conventions.md) (string)",
            "git_sha": "commit of the writing source tree, when known (string, optional)",
            "config_sha256": "SHA-256 of the full resolved configuration (hex string)",
            "config_slice": "configuration fields the stage read (canonical JSON)",
            "inputs": "input name -> input product key (JSON object)",
            "conditions": "elevation_deg, derotation_deg, validity ... (JSON object)",
            "metadata": "free-form extras (JSON object)",
            "header_sha256": (
                "SHA-256 of the canonical JSON of every other root attribute (decoded) and, "
                "per dataset, its name, shape, units, dims, dtype and sha256 (hex string)"
            ),
        },
        "dataset_attributes": {
            "units": "SI unit of the values ('1' when dimensionless) (string)",
            "dims": "one name per axis (JSON list of strings)",
            "dtype": "little-endian numpy dtype string, e.g. '<f4' (string)",
            "sha256": "SHA-256 of the C-contiguous little-endian array bytes (hex string)",
        },
        "dataset_storage": (
            "non-empty datasets of rank >= 1 are chunked (a few MiB per chunk) with the "
            "Fletcher32 filter; 0-d and empty datasets are contiguous"
        ),
        "products": types,
    }


#: Types that no stage writes (yet): ``misregistration`` is written by the SPRINT
#: estimation (:mod:`morfeo_calib.misregistration.product`; open, and nothing required:
#: an estimate may hold no pair, and its layout is still evolving); ``ncpa_preset`` by
#: ``morfeo-calib ncpa preset`` (:func:`morfeo_calib.ncpa.preset.make_preset`);
#: ``validation_report`` is a reserved name, with no writer and no dataset declared
#: until its stage lands.
_NO_STAGE = (
    ProductType(
        "pupil_registration",
        1,
        "Pupil-image registration per WFS fitted from subaperture flux maps: shift "
        "[subaperture, lenslet axes], magnification, anamorphosis, their noise covariance, "
        "the flux map and the normalised residual; validity per WFS.",
        datasets=(
            DatasetSpec("wfs/*/registration", "1", ("field",), "PupilImage fields", False),
            DatasetSpec("wfs/*/covariance", "1", ("param", "param"), "noise covariance", False),
            DatasetSpec("wfs/*/flux", "1", ("v", "u"), "measured flux per lenslet", False),
            DatasetSpec("wfs/*/flux_std", "1", ("v", "u"), "its 1-sigma noise", False),
            DatasetSpec("wfs/*/residual", "1", ("v", "u"), "(F - M) / sigma", False),
        ),
        closed=False,
        gate=GateCoverage(
            ("not_read_by_rtc",),
            reason="an estimate build applies to the configuration's WFS pupil model: the "
            "products built with it are judged, the RTC never loads it",
        ),
    ),
    ProductType(
        "misregistration",
        1,
        "SPRINT estimate: per (WFS, DM) pair the parameters (shift [m], rotation [rad], "
        "magnification, anamorphosis), their noise covariance and iteration history; the "
        "combined per-DM placement and per-WFS pupil terms, validity and degeneracies.",
        datasets=(
            DatasetSpec("pairs/*/*/values", "SI", ("parameter",), "estimated parameters", False),
            DatasetSpec("pairs/*/*/std", "SI", ("parameter",), "1-sigma noise", False),
            DatasetSpec(
                "pairs/*/*/covariance", "SI", ("parameter", "parameter"), "noise covariance", False
            ),
            DatasetSpec("pairs/*/*/history", "SI", ("iteration", "parameter"), "", False),
            DatasetSpec("pairs/*/*/optical_gains", "1", ("probe",), "per probe mode", False),
            DatasetSpec("dms/*/misregistration", "SI", ("field",), "combined placement", False),
            DatasetSpec("dms/*/covariance", "SI", ("parameter", "parameter"), "", False),
            DatasetSpec("wfs/*/pupil", "SI", ("parameter",), "per-WFS pupil terms", False),
            DatasetSpec("wfs/*/covariance", "SI", ("parameter", "parameter"), "", False),
        ),
        closed=False,
        gate=GateCoverage(
            ("not_read_by_rtc",),
            reason="an estimate build applies to the DM placement: the products built with "
            "it are judged (dm_interaction_* against the runner's true placement), the RTC "
            "never loads it",
        ),
    ),
    ProductType(
        "ncpa_preset",
        1,
        "Truth-sensing preset for one observing condition: LGS modal offsets [m] and slope "
        "offsets per LGS WFS [rad], Ref slope offsets per Ref WFS [rad], with the LUT key "
        "and version used.",
        required_conditions=("elevation_deg", "derotation_deg", "sodium_altitude_m"),
        datasets=(
            DatasetSpec("basis_noll", "1", ("mode",), "Noll index of each Zernike basis mode"),
            DatasetSpec("lgs/coefficients", "m", ("mode",), "LGS-path Zernike coefficients"),
            DatasetSpec("lgs/modal_offsets", "m", ("dm_mode",), "HO modal offsets r"),
            DatasetSpec("lgs/slope_offsets/*", "rad", ("slope",), "per LGS WFS"),
            DatasetSpec("ref/coefficients/*", "m", ("mode",), "per Ref WFS", False),
            DatasetSpec("ref/slope_offsets/*", "rad", ("slope",), "per Ref WFS", False),
        ),
        gate=GateCoverage(
            ("closed_loop",),
            ("ncpa_preset_*",),
            reason="the offsets the RTC loads at its condition, run in the runner's HO and "
            "Ref loops against its own NCPA truth",
        ),
    ),
    ProductType(
        "validation_report",
        1,
        "Closed-loop validation of products against the independent reference runner (reserved).",
        gate=GateCoverage(
            ("not_read_by_rtc",), reason="the gate's own verdict, not a control product"
        ),
    ),
)

#: Types with no writer yet (they declare no dataset).
RESERVED = ("validation_report",)


def builtin_types() -> list[ProductType]:
    """Every product type the project declares: those of the stages found by
    :func:`morfeo_calib.plugins.stage_modules`, then :data:`_NO_STAGE`."""
    from morfeo_calib.plugins import stage_modules, stages_of

    out: dict[str, ProductType] = {}
    for modname in stage_modules():
        for st in stages_of(importlib.import_module(modname)):
            pt = getattr(st, "product_type", None)
            if not isinstance(pt, ProductType):
                continue
            old = out.get(pt.name)
            if old is not None and old != pt:
                raise ValueError(f"product type {pt.name!r} is declared twice, differently")
            out[pt.name] = pt
    for pt in _NO_STAGE:
        out.setdefault(pt.name, pt)
    return list(out.values())


def _load_builtin() -> None:
    """Register :func:`builtin_types` once (on the first lookup)."""
    global _builtin_loaded
    if _builtin_loaded:
        return
    with _builtin_lock:
        if _builtin_loaded:
            return
        _builtin_loaded = True  # set first: a stage module's import may look a type up
        try:
            for pt in builtin_types():
                with _lock:
                    taken = pt.name in _types
                if not taken:  # an explicit earlier registration (plugin, test) wins
                    register(pt)
        except BaseException:
            _builtin_loaded = False
            raise
