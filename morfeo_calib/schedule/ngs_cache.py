"""What the LO products of a node share, computed once: the LO → DM combiner (per DM
geometry) and the LO sensing geometry of a field rotation (per node).

``lo_reconstructor`` stores the combiner ``C[dm_command, lo_mode]``
(:func:`~morfeo_calib.tomography.low_order.lo_to_dm_commands`) beside the reconstructor.
It depends on the telescope and the DMs only — not on the NGS asterism nor on the field
rotation — and costs a minute at full scale, while the reconstructor of a new
field-rotation node costs milliseconds. This memo keeps the last few combiners by the
content of the fields they are built from, so that a process rebuilding LO nodes (``schedule
build --with-ngs``, the bench) computes the combiner once. Results are copies: the cached
arrays are never handed out.

The LO sensing geometry (:func:`lo_node_geometry`): the stacked LO interaction
``D[slope, lo_mode]`` and its row slices, the slope weights (inverse noise variances) and
each sensor's tip-tilt noise variance, for the NGS frame of one field rotation. The
``lo_reconstructor`` of a node and its 7 ``multirate_lut`` patterns all solve on this one
geometry (they differ only in the rows a validity pattern keeps), so a node computes it
once instead of eight times; the reduced solve of each pattern stays as it was. The
values are exactly those of :func:`~morfeo_calib.tomography.low_order.lo_interaction`,
:func:`~morfeo_calib.tomography.low_order.lo_weights` and
:func:`~morfeo_calib.tomography.low_order.lo_tip_tilt_variances` on
:func:`~morfeo_calib.schedule.conditions.ngs_frame` (same calls, same inputs: bit for
bit; tested). The key is the content of what they read (telescope, WFS, NGS, NGS
centroiding windows and sky) and the
field rotation's exact value. Nothing of it is field-rotation independent in general:
the 2×2 LO WFS's lenslets turn over the pupil's spiders, which changes its illuminated
fractions (noise) and focus gradients, and the full-aperture sensors' tilt columns turn
with the NGS positions and lenslet axes.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.modes.stage import DM_GEOMETRY_READS
from morfeo_calib.pipeline.keys import config_slice
from morfeo_calib.products.canonical import canonical_json

#: What the combiner reads (:func:`~morfeo_calib.tomography.low_order.lo_to_dm_commands`):
#: the telescope and the DM geometry (not the mis-registration).
COMBINER_READS = ("telescope", *DM_GEOMETRY_READS)
_MAX = 4
_cache: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()


def _key(cfg: SystemConfig) -> str:
    return hashlib.sha256(canonical_json(config_slice(cfg, COMBINER_READS)).encode()).hexdigest()


def lo_combiner(cfg: SystemConfig) -> dict[str, np.ndarray]:
    """``lo_to_dm_commands(cfg)``, memoised on the telescope and DM fields."""
    from morfeo_calib.tomography.low_order import lo_to_dm_commands

    k = _key(cfg)
    if k not in _cache:
        _cache[k] = {name: np.array(c, copy=True) for name, c in lo_to_dm_commands(cfg).items()}
        while len(_cache) > _MAX:
            _cache.popitem(last=False)
    _cache.move_to_end(k)
    return {name: c.copy() for name, c in _cache[k].items()}


@dataclass(frozen=True, eq=False)
class LONodeGeometry:
    """The LO sensing geometry of one field rotation (module docstring); arrays read-only.

    ``d[slope, lo_mode]`` [rad per unit of LO mode], ``slices[k]`` the rows of LO sensor
    ``k`` (config order), ``weights[slope]`` [rad⁻²], ``tt_variances[k]`` [rad²].
    """

    d: np.ndarray
    slices: tuple[slice, ...]
    weights: np.ndarray
    tt_variances: np.ndarray

    def reconstructor(
        self, validity: tuple[bool, ...] | None = None
    ) -> tuple[np.ndarray, tuple[int, ...]]:
        """``lo_reconstructor(turned cfg, validity)``: ``(R[lo_mode, slope], observed)``."""
        from morfeo_calib.multirate.lut import reduced_reconstructor
        from morfeo_calib.tomography.low_order import LO_PRIORITY

        v = (True,) * len(self.slices) if validity is None else tuple(validity)
        return reduced_reconstructor(self.d, self.slices, v, self.weights, LO_PRIORITY)

    def dc_weights(self, validity: tuple[bool, ...]) -> np.ndarray:
        """``lo_dc_weights(turned cfg, validity)``: tip-tilt DC weights (sum 1)."""
        from morfeo_calib.multirate.lut import dc_weights

        return dc_weights(validity, self.tt_variances)


_GEOMETRY_MAX = 16
_geometry: OrderedDict[str, LONodeGeometry] = OrderedDict()
_lock = threading.Lock()


def _dump(models) -> list:
    return [m.model_dump(mode="json") for m in models]


def _geometry_key(cfg: SystemConfig, field_rotation_deg: float) -> str:
    doc = {
        "telescope": cfg.telescope.model_dump(mode="json"),
        "lo_wfs": _dump(w for w in cfg.wfs if w.kind == "lo"),
        "ngs": _dump(cfg.ngs),
        "ngs_centroiding": cfg.ngs_centroiding.model_dump(mode="json"),
        "field_rotation_deg": repr(float(field_rotation_deg)),
    }
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


def lo_node_geometry(cfg: SystemConfig, field_rotation_deg: float) -> LONodeGeometry:
    """The LO geometry of ``cfg`` (at field rotation 0) turned by ``field_rotation_deg``
    [deg], memoised on the telescope, WFS and NGS fields and the angle."""
    from morfeo_calib.schedule.conditions import FIELD_ROTATION, ngs_frame
    from morfeo_calib.tomography import low_order as lo

    k = _geometry_key(cfg, field_rotation_deg)
    with _lock:
        hit = _geometry.get(k)
        if hit is not None:
            _geometry.move_to_end(k)
            return hit
    turned = ngs_frame(cfg, {FIELD_ROTATION: float(field_rotation_deg)})
    d, slices = lo.lo_interaction(turned)
    noises = lo.lo_slope_noises(turned)  # once per sensor for weights and variances
    g = LONodeGeometry(
        _readonly(d),
        tuple(slices),
        _readonly(lo.weights_from_noises(noises)),
        _readonly(lo.tip_tilt_variances_from_noises(noises)),
    )
    with _lock:
        _geometry[k] = g
        while len(_geometry) > _GEOMETRY_MAX:
            _geometry.popitem(last=False)
    return g
