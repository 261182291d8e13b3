"""The LGS-path NCPA look-up table: what the ``ncpa_lut`` product holds and how it is read.

Content (SI; docs/ncpa.md for the product layout):

* ``coefficients[el, rot, na, k]`` [m RMS]: the LGS-path NCPA on the Zernike basis
  ``basis_noll`` (Noll 5 …) at every node of the axes (:mod:`morfeo_calib.ncpa.axes`);
* ``modal_images[dm_mode, k]`` [m/m]: the HO modal offset of a unit Zernike
  (:func:`morfeo_calib.ncpa.model.modal_images`), so that the **modal offsets**
  ``r = M·c`` [m RMS per HO mode, DMs stacked in configuration order] — the seed's
  ``r(k)`` of ``c(k) = f·Δc(k) + r(k)`` — are ``modal_offsets[el, rot, na, dm_mode]``;
* ``slope_images/<LGS WFS>[slope, k]`` [rad/m]: so that the **slope offsets** of that
  WFS (to subtract from its measurements) are ``s = G·c``;
* ``interpolation_error[el, rot, na]`` [m RMS]: the bound of the linear-interpolation
  error around each node (:func:`morfeo_calib.ncpa.axes.interpolation_error`);
* ``counts[el, rot, na]``: observations behind each node (0: from the model).

Versions: the ``ncpa_lut`` stage writes version 1 (the root, from the calibrated model);
``ncpa update`` writes version n + 1 with ``inputs = {"parent": <key of n>}`` and
``metadata.root_key``, never editing a product in place. :func:`lut_head` follows the
lineage to the newest version.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from morfeo_calib.errors import ProductNotFoundError
from morfeo_calib.ncpa.axes import LUTAxes, Weights, interpolate, interpolation_error, weights
from morfeo_calib.products.product import Dataset, Product

PRODUCT = "ncpa_lut"


@dataclass(frozen=True, eq=False)
class NCPALut:
    """An NCPA LUT in memory (module docstring)."""

    axes: LUTAxes
    basis_noll: tuple[int, ...]
    coefficients: np.ndarray  # (n_el, n_rot, n_na, k) [m]
    modal_images: np.ndarray  # (n_dm_modes, k)
    slope_images: dict[str, np.ndarray]  # LGS WFS -> (n_slopes, k)
    counts: np.ndarray | None = None  # (n_el, n_rot, n_na)
    dm_modes: dict[str, int] = field(default_factory=dict)
    version: int = 1
    key: str | None = None
    root_key: str | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=float)
        k = len(self.basis_noll)
        if c.shape != self.axes.shape + (k,):
            raise ValueError(
                f"coefficients of shape {c.shape}, axes × basis {self.axes.shape + (k,)}"
            )
        if self.modal_images.shape[1] != k:
            raise ValueError("modal_images must have one column per basis mode")
        object.__setattr__(self, "coefficients", c)
        if self.counts is None:
            object.__setattr__(self, "counts", np.zeros(self.axes.shape, dtype=np.int64))

    @property
    def modal_offsets(self) -> np.ndarray:
        """``r = M·c`` at every node: (n_el, n_rot, n_na, n_dm_modes) [m]."""
        return self.coefficients @ self.modal_images.T

    @property
    def interpolation_error(self) -> np.ndarray:
        return interpolation_error(self.coefficients)

    def weights(self, elevation_deg: float, derotation_deg: float, sodium_m: float) -> Weights:
        return weights(self.axes, elevation_deg, derotation_deg, sodium_m)

    def coefficients_at(self, elevation_deg: float, derotation_deg: float, sodium_m: float):
        """(Zernike coefficients [m], interpolation-error bound [m], clamped axes)."""
        w = self.weights(elevation_deg, derotation_deg, sodium_m)
        err = self.interpolation_error
        bound = max(float(err[n]) for n in w.nodes)
        return interpolate(self.coefficients, w), bound, w.clamped

    def to_datasets(self) -> dict[str, Dataset]:
        cell = ("elevation", "derotation", "sodium_altitude")
        out = {
            "axes/elevation_deg": Dataset(self.axes.elevation_deg, "deg", ("elevation",)),
            "axes/derotation_deg": Dataset(self.axes.derotation_deg, "deg", ("derotation",)),
            "axes/sodium_altitude_m": Dataset(
                self.axes.sodium_altitude_m, "m", ("sodium_altitude",)
            ),
            "basis_noll": Dataset(np.asarray(self.basis_noll, dtype=np.int64), "1", ("mode",)),
            "coefficients": Dataset(self.coefficients, "m", cell + ("mode",)),
            "modal_images": Dataset(self.modal_images, "m/m", ("dm_mode", "mode")),
            "modal_offsets": Dataset(self.modal_offsets, "m", cell + ("dm_mode",)),
            "interpolation_error": Dataset(self.interpolation_error, "m", cell),
            "counts": Dataset(np.asarray(self.counts, dtype=np.int64), "1", cell),
        }
        for name, g in self.slope_images.items():
            out[f"slope_images/{name}"] = Dataset(g, "rad/m", ("slope", "mode"))
        return out

    def metadata(self) -> dict:
        return {
            "version": int(self.version),
            "root_key": self.root_key,
            "elevation_margin_deg": float(self.axes.elevation_margin_deg),
            "sodium_margin_m": float(self.axes.sodium_margin_m),
            "dm_modes": dict(self.dm_modes),
            "lgs_wfs": list(self.slope_images),
        }

    @classmethod
    def from_product(cls, p: Product) -> NCPALut:
        d = p.datasets
        md = p.metadata
        axes = LUTAxes(
            d["axes/elevation_deg"].data,
            d["axes/derotation_deg"].data,
            d["axes/sodium_altitude_m"].data,
            float(md.get("elevation_margin_deg", 0.0)),
            float(md.get("sodium_margin_m", 0.0)),
        )
        slopes = {
            n: np.asarray(d[f"slope_images/{n}"].data, dtype=float) for n in md.get("lgs_wfs", [])
        }
        return cls(
            axes=axes,
            basis_noll=tuple(int(j) for j in d["basis_noll"].data),
            coefficients=np.asarray(d["coefficients"].data, dtype=float),
            modal_images=np.asarray(d["modal_images"].data, dtype=float),
            slope_images=slopes,
            counts=np.asarray(d["counts"].data),
            dm_modes={str(k): int(v) for k, v in md.get("dm_modes", {}).items()},
            version=int(md.get("version", 1)),
            key=p.key,
            root_key=md.get("root_key") or p.key,
        )


def rms(coefficients: np.ndarray) -> float:
    """RMS OPD [m] of a Zernike expansion (orthonormal over the unit disc)."""
    return float(math.sqrt(float(np.sum(np.asarray(coefficients, dtype=float) ** 2))))


def lut_head(store, root_key: str) -> str:
    """Key of the newest ``ncpa_lut`` descending from ``root_key`` (itself when none does):
    the longest chain of ``inputs.parent`` links, the most recent at equal length."""
    entries = store.entries(PRODUCT)
    if not any(e.key == root_key for e in entries):
        raise ProductNotFoundError(
            f"no ncpa_lut {root_key[:12]}… in store {store.root}: build it first "
            "(morfeo-calib build ncpa_lut --config FILE --store DIR)"
        )
    children: dict[str, list] = {}
    for e in entries:
        parent = e.inputs.get("parent")
        if parent:
            children.setdefault(parent, []).append(e)
    best = (0, "", root_key)
    stack = [(root_key, 0, "")]
    while stack:
        key, depth, created = stack.pop()
        if (depth, created) > best[:2]:
            best = (depth, created, key)
        for c in children.get(key, []):
            stack.append((c.key, depth + 1, c.created_utc))
    return best[2]


def updated_product(cfg, parent: Product, outcome, digest: str, sources: list[str]) -> Product:
    """The ``ncpa_lut`` product of a telemetry update (:mod:`morfeo_calib.ncpa.update`):
    version + 1, ``inputs = {"parent": parent.key}``, keyed by the parent, the fitted
    telemetry and the fit settings — a new product, the parent is left as it is."""
    import hashlib

    from morfeo_calib.config.loader import config_sha256
    from morfeo_calib.products.canonical import canonical_json

    lut = outcome.lut
    settings = cfg.ncpa.update.model_dump(mode="json")
    doc = {"product": PRODUCT, "parent": parent.key, "telemetry": digest, "settings": settings}
    key = hashlib.sha256(canonical_json(doc).encode()).hexdigest()
    err = lut.interpolation_error
    return Product(
        product=PRODUCT,
        key=key,
        datasets=lut.to_datasets(),
        config_sha256=config_sha256(cfg),
        config_slice={"ncpa.update": settings},
        inputs={"parent": parent.key},
        conditions={},
        metadata={
            **lut.metadata(),
            "source": "telemetry",
            "parent_key": parent.key,
            "telemetry_sha256": digest,
            "observations": list(sources),
            "updated_cells": int(outcome.updated_cells),
            "max_change_nm": float(outcome.max_change_m / 1e-9),
            "rejected": list(outcome.rejected),
            "out_of_span_fraction": dict(outcome.out_of_span),
            "max_interpolation_error_nm": float(np.max(err) / 1e-9),
            "max_rms_nm": float(np.max(np.linalg.norm(lut.coefficients, axis=-1)) / 1e-9),
        },
    )
