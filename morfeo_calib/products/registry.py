"""Registry of product types: name, schema version, required datasets and conditions.

Every product file names its type and the schema version it was written with. A reader
refuses a type it does not know and a schema version newer than the registered one
(:class:`~morfeo_calib.errors.ProductIntegrityError`, exit code 3); older versions are
read as they are (stages that need a newer layout rebuild them, since the schema version
is part of the product key).

The pipeline's own product types are registered when this module is imported. Plugins and
tests add more with :func:`register`. :func:`products_schema` describes every registered
type and the file format; ``morfeo-calib config schema`` writes it to
``schemas/products.json``.

``required_datasets`` holds dataset names or shell-style patterns (:mod:`fnmatch`,
case-sensitive; ``*`` also matches ``/``, so ``"blocks/*/D"`` matches
``"blocks/LGSWFS1/M4/D"``): each pattern must match at least one dataset.
``required_conditions`` lists the condition names a product of that type must carry
(``elevation_deg`` …). Both are checked on write, and on read for files of the current
schema version.
"""

from __future__ import annotations

import fnmatch
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from morfeo_calib import CONVENTIONS_VERSION
from morfeo_calib.errors import ProductIntegrityError
from morfeo_calib.products.product import TYPE_NAME_RE

#: Version of the on-disk layout (root and dataset attributes), independent of the types.
FILE_FORMAT_VERSION = 1


@dataclass(frozen=True)
class ProductType:
    """A kind of product the pipeline writes (see module docstring for the patterns)."""

    name: str
    schema_version: int
    description: str
    required_datasets: tuple[str, ...] = ()
    required_conditions: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.schema_version, int) or isinstance(self.schema_version, bool):
            raise TypeError(f"schema_version must be an int, got {self.schema_version!r}")
        if self.schema_version < 1:
            raise ValueError(f"schema_version must be >= 1, got {self.schema_version}")
        object.__setattr__(self, "required_datasets", tuple(self.required_datasets))
        object.__setattr__(self, "required_conditions", tuple(self.required_conditions))

    def problems(self, dataset_names: Iterable[str], conditions: Mapping) -> list[str]:
        """What a product with these datasets and conditions lacks (empty when complete)."""
        names = list(dataset_names)
        out = []
        for pattern in self.required_datasets:
            if not any(fnmatch.fnmatchcase(n, pattern) for n in names):
                out.append(f"missing required dataset {pattern!r}")
        for cond in self.required_conditions:
            if cond not in conditions:
                out.append(f"missing required condition {cond!r}")
        return out

    def to_json(self) -> dict:
        return {
            "schema_version": self.schema_version,
            "description": self.description,
            "required_datasets": list(self.required_datasets),
            "required_conditions": list(self.required_conditions),
        }


_lock = threading.Lock()
_types: dict[str, ProductType] = {}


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
    """The registered type ``name``; unknown → :class:`ProductIntegrityError` (exit 3)."""
    with _lock:
        pt = _types.get(name)
        if pt is None:
            known = ", ".join(sorted(_types)) or "none"
            raise ProductIntegrityError(f"unknown product type {name!r} (registered: {known})")
        return pt


def names() -> list[str]:
    """Names of all registered types, sorted."""
    with _lock:
        return sorted(_types)


def products_schema() -> dict:
    """JSON-serialisable description of the product file format and every registered type."""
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


_BUILTIN = (
    ProductType(
        "modal_basis",
        1,
        "Modes-to-commands M2C[actuator, mode] of every DM and reconstruction layer [m per m "
        "RMS], with the actuator positions [m] and the KL modal variances [m²].",
    ),
    ProductType(
        "virtual_to_physical",
        1,
        "Π_misreg per DM: physical modal commands from ideal ones [m/m].",
    ),
    ProductType(
        "interaction",
        1,
        "Synthetic interaction matrices D_DM[slope, mode] per (WFS, DM) block [rad/m], zonal "
        "blocks and the LGS mis-registration sensitivities.",
    ),
    ProductType(
        "layer_interaction",
        1,
        "Synthetic interaction matrices D[slope, mode] per (WFS, reconstruction layer) block "
        "[rad/m], with the WFS subaperture geometry.",
    ),
    ProductType(
        "misregistration",
        1,
        "SPRINT estimate: per (WFS, DM) pair the parameters (shift [m], rotation [rad], "
        "magnification, anamorphosis), their noise covariance and iteration history; the "
        "combined per-DM placement and per-WFS pupil terms, validity and degeneracies.",
    ),
    ProductType(
        "reconstructor",
        1,
        "Tomographic MMSE reconstructor R[mode, slope] from LGS slopes to layer modes [m/rad].",
    ),
    ProductType(
        "projection",
        1,
        "Projection P[dm_command, layer_mode] from reconstructed layers to DM commands over "
        "the projection directions.",
    ),
    ProductType(
        "ttf_filter",
        1,
        "Tip-tilt-focus filter of LGS slopes, stored as its low-rank projector (never the "
        "dense identity-minus-projector).",
    ),
    ProductType(
        "command_matrix",
        1,
        "High-order command matrix Mc[dm_command, slope] [m/rad].",
    ),
    ProductType(
        "polc",
        1,
        "Pseudo-open-loop control data: DM-to-slope matrices used to rebuild open-loop slopes.",
    ),
    ProductType(
        "lo_reconstructor",
        1,
        "Low-order (NGS tip-tilt / focus) reconstructor from LO WFS slopes to LO modes.",
    ),
    ProductType(
        "ref_reconstructor",
        1,
        "Reference (truth-sensing) reconstructor from reference WFS slopes to slow offsets.",
    ),
    ProductType(
        "temporal_filters",
        1,
        "Temporal controller coefficients (integrator, IIR, complementary filters) per loop.",
    ),
    ProductType(
        "multirate_lut",
        1,
        "Look-up tables indexed by sensor-validity pattern and integration-time tables.",
    ),
    ProductType(
        "ncpa_lut",
        1,
        "LGS-path NCPA look-up table over elevation x derotation x sodium altitude: Zernike "
        "coefficients [m], HO modal offsets [m] and modal/slope images, interpolation-error "
        "bound [m], observation counts; versioned (inputs.parent) by telemetry updates.",
        required_datasets=(
            "coefficients",
            "modal_offsets",
            "modal_images",
            "basis_noll",
            "axes/*",
            "interpolation_error",
            "counts",
        ),  # fmt: skip
    ),
    ProductType(
        "ncpa_preset",
        1,
        "Truth-sensing preset for one observing condition: LGS modal offsets [m] and slope "
        "offsets per LGS WFS [rad], Ref slope offsets per Ref WFS [rad], with the LUT key "
        "and version used.",
        required_datasets=("lgs/modal_offsets", "lgs/slope_offsets/*", "lgs/coefficients"),
        required_conditions=("elevation_deg", "derotation_deg", "sodium_altitude_m"),
    ),
    ProductType(
        "ref_gain_lut",
        1,
        "Ref integrator gain per (NGS R magnitude, frame rate) minimising noise + TIQSA "
        "leakage + NCPA tracking, with the cost terms [nm].",
        required_datasets=("gain", "r_magnitude", "frame_rate_hz"),
    ),
    ProductType(
        "validation_report",
        1,
        "Closed-loop validation of products against the independent reference runner.",
    ),
)

for _pt in _BUILTIN:
    register(_pt)
del _pt
