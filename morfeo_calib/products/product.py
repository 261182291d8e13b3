"""In-memory form of a product: named arrays with units and dimension names, plus provenance.

A :class:`Product` is what a stage returns and what :func:`~morfeo_calib.products.hdf5io.
read_product` gives back. It is one instance of a registered product type
(:mod:`morfeo_calib.products.registry`), identified by its content-hash ``key``.

Conventions (see docs/conventions.md): values are SI (metres, radians, seconds, metres of
OPD for phase and DM commands, radians for Shack-Hartmann slopes); every array carries its
``units`` (``"m"``, ``"rad"``, ``"m/rad"``, ``"1"`` for dimensionless …) and one name per
axis in ``dims`` (``("slope", "mode")`` for an interaction matrix ``D[slope, mode]``).

Dataset names may contain ``/``: ``"blocks/LGSWFS1/M4/D"`` is stored as the dataset ``D`` in
the nested HDF5 groups ``blocks/LGSWFS1/M4``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Array kinds a dataset may hold: bool, signed/unsigned integers, floats, complex.
SUPPORTED_KINDS = "biufc"

_KEY_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$")
_NAME_PART_RE = re.compile(r"^[A-Za-z0-9_+\-][A-Za-z0-9_.+\-]*$")
TYPE_NAME_RE = re.compile(r"^[a-z][a-z0-9_]{0,63}$")


def canonical_dtype(dtype: np.dtype) -> np.dtype:
    """The little-endian form of ``dtype`` that products are stored and hashed in."""
    dtype = np.dtype(dtype)
    if dtype.kind not in SUPPORTED_KINDS:
        raise TypeError(
            f"unsupported dtype {dtype} (kind {dtype.kind!r}); datasets hold bool, integer, "
            "float or complex arrays"
        )
    return dtype.newbyteorder("<") if dtype.byteorder == ">" else dtype


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def normalise_json(obj: Any, what: str) -> Any:
    """Return ``obj`` as it will read back from JSON (tuples → lists, numpy scalars → Python).

    Raises ``ValueError`` naming ``what`` when ``obj`` holds something JSON cannot carry
    (NaN or infinity included: conditions and configuration slices must be finite).
    """
    try:
        text = json.dumps(obj, default=_json_default, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} is not JSON-serialisable: {exc}") from None
    return json.loads(text)


def check_dataset_name(name: str) -> None:
    """Raise ``ValueError`` unless ``name`` is a valid ``/``-separated dataset path."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"dataset name must be a non-empty string, got {name!r}")
    for part in name.split("/"):
        if not _NAME_PART_RE.match(part):
            raise ValueError(
                f"invalid dataset name {name!r}: each '/'-separated part must be non-empty, "
                "start with a letter, digit, '_', '+' or '-', and contain only those and '.'"
            )


@dataclass(frozen=True, eq=False)
class Dataset:
    """One named array of a product.

    ``data`` is any bool, integer, float or complex array (0-d included), ``units`` its
    physical unit in SI (``"1"`` when dimensionless) and ``dims`` one name per axis, so
    ``len(dims) == data.ndim``.
    """

    data: np.ndarray
    units: str
    dims: tuple[str, ...]

    def __post_init__(self) -> None:
        data = np.asarray(self.data)
        canonical_dtype(data.dtype)
        dims = tuple(self.dims)
        if not isinstance(self.units, str):
            raise TypeError(f"units must be a string, got {self.units!r}")
        if not all(isinstance(d, str) and d for d in dims):
            raise TypeError(f"dims must be non-empty strings, got {dims!r}")
        if len(dims) != data.ndim:
            raise ValueError(
                f"dims {dims!r} name {len(dims)} axes but the array has {data.ndim} "
                f"(shape {data.shape})"
            )
        object.__setattr__(self, "data", data)
        object.__setattr__(self, "dims", dims)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.data.shape

    @property
    def dtype(self) -> np.dtype:
        return self.data.dtype


@dataclass(eq=False)
class Product:
    """One product instance: its type, content-hash key, arrays and provenance.

    * ``product`` — registered product type (``"interaction"``, ``"command_matrix"`` …);
    * ``key`` — content hash identifying the instance (letters, digits, ``.``, ``_``, ``-``;
      it becomes the file name ``<key>.h5``);
    * ``datasets`` — name → :class:`Dataset`; names may contain ``/`` (nested groups);
    * ``config_sha256`` — :func:`~morfeo_calib.config.loader.config_sha256` of the full
      configuration the product was built from;
    * ``config_slice`` — the part of the configuration the stage read (JSON-serialisable);
    * ``inputs`` — input name → key of the input product;
    * ``conditions`` — the conditions it holds for (``elevation_deg``, ``derotation_deg``,
      ``validity`` …), JSON-serialisable;
    * ``metadata`` — free-form JSON-serialisable extras (solver settings, timings …);
    * ``provenance`` — filled by the reader from the file's root attributes
      (``schema_version``, ``created_utc``, ``software_version``, ``conventions_version``,
      ``git_sha``); ignored when writing.

    JSON fields are normalised on construction (tuples become lists, numpy scalars Python
    numbers), so a product compares equal to what reads back.
    """

    product: str
    key: str
    datasets: dict[str, Dataset]
    config_sha256: str
    config_slice: dict
    inputs: dict[str, str]
    conditions: dict
    metadata: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.product, str) or not TYPE_NAME_RE.match(self.product):
            raise ValueError(
                f"invalid product type name {self.product!r}: lower-case letters, digits and "
                "'_', starting with a letter"
            )
        if not isinstance(self.key, str) or not _KEY_RE.match(self.key):
            raise ValueError(
                f"invalid product key {self.key!r}: 1-200 letters, digits, '.', '_' or '-', "
                "starting with a letter or digit"
            )
        if not isinstance(self.config_sha256, str):
            raise TypeError(f"config_sha256 must be a string, got {self.config_sha256!r}")
        names = sorted(self.datasets)
        for name in names:
            check_dataset_name(name)
            ds = self.datasets[name]
            if not isinstance(ds, Dataset):
                raise TypeError(f"dataset {name!r} must be a Dataset, got {type(ds).__name__}")
        groups = {name.rsplit("/", 1)[0] for name in names if "/" in name}
        groups |= {g.rsplit("/", i)[0] for g in groups for i in range(1, g.count("/") + 1)}
        for name in names:
            if name in groups:
                raise ValueError(f"dataset {name!r} cannot also be a group holding other datasets")
        for what in ("config_slice", "inputs", "conditions", "metadata"):
            value = normalise_json(getattr(self, what), what)
            if not isinstance(value, dict):
                raise TypeError(f"{what} must be a dict, got {type(value).__name__}")
            setattr(self, what, value)
        for name, key in self.inputs.items():
            if not isinstance(key, str):
                raise TypeError(f"inputs[{name!r}] must be a product key string, got {key!r}")
