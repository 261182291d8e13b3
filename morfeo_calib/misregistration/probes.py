"""Probe modes of a DM for SPRINT: which columns of its modal basis are pushed.

Probe modes are Noll-like 1-based indices into the DM's controlled modal basis
(:func:`~morfeo_calib.modes.planes.modal_basis`: column ``j − first_mode`` of its M2C).
``misregistration.probe_modes[dm]`` in the configuration fixes them for a DM (each must
be one of the DM's controlled modes); a DM not named gets the automatic choice below.

**Automatic choice.** Every controlled mode of radial order ``n ≤ n_max`` (Noll index
``≤ (n_max + 1)(n_max + 2)/2``), with ``n_max = ⌊N / 2⌋`` and ``N = metapupil / pitch``
the number of actuators across the DM's meta-pupil (mini: M4 → modes 2…21, DM2 → 5…15,
DM1 → 2…15). A mode of radial order ``n`` has about ``n/2`` cycles across the meta-pupil,
so these have periods of at least ~4 pitches. Why this cut, from the gain-normalised
meta-sensitivity of every mode of mini's DMs seen by LGSWFS1 (30° zenith):

* every such mode reacts to shifts, rotation and magnification: the gain-free change of
  its column is ~0.4…1.3 of the column's norm per pitch of displacement for shifts and
  rotation, ~0.2…0.9 for magnification (a per-probe gain cannot absorb it);
* their response is still close to the working-point model after a 0.8-pitch shift
  (column correlation ≥ 0.6 for M4 modes ≤ 21, ≥ 0.6 for DM2 ≤ 15 and DM1 ≤ 15), whereas
  the highest modes decorrelate (M4 modes ≥ 45: ≤ 0.3, some change sign): beyond
  ~0.5 pitch they would pull the estimate to a wrong solution. The lowest modes make the
  capture range; their number (~1…2 × the actuators across) averages the noise.

Tip/tilt/focus-like modes are kept: at the conjugation altitude an off-axis footprint
does not see them as pure gains.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.modes.planes import ModalBasis, PlaneModel, modal_basis, plane_models

#: Fewest automatic probes (when the basis has them): more than the six parameters.
MIN_AUTOMATIC_PROBES = 8


def _dm(cfg: SystemConfig, dm_name: str) -> PlaneModel:
    pm = plane_models(cfg).get(dm_name)
    if pm is None or pm.kind != "dm":
        raise KeyError(f"no DM named {dm_name!r}; known: {[d.name for d in cfg.dms]}")
    return pm


def automatic_probe_modes(cfg: SystemConfig, dm_name: str) -> tuple[int, ...]:
    """The automatic probes of ``dm_name`` (module docstring), Noll-like indices."""
    pm = _dm(cfg, dm_name)
    if pm.basis == "zonal":
        raise ValueError(f"{dm_name}: a zonal basis has no modal probes; configure probe_modes")
    pitch = {d.name: d.pitch_m for d in cfg.dms}[dm_name]
    n_max = max(int(pm.metapupil_m / pitch // 2), 1)
    last = (n_max + 1) * (n_max + 2) // 2
    first, stop = pm.first_mode, pm.first_mode + pm.n_modes
    last = min(max(last, first + MIN_AUTOMATIC_PROBES - 1), stop - 1)
    return tuple(range(first, last + 1))


def probe_modes(cfg: SystemConfig, dm_name: str) -> tuple[int, ...]:
    """Probe modes of ``dm_name``: ``cfg.misregistration.probe_modes[dm_name]`` when set
    (each must be a controlled mode of the DM), else :func:`automatic_probe_modes`."""
    configured = cfg.misregistration.probe_modes.get(dm_name)
    if configured is None:
        return automatic_probe_modes(cfg, dm_name)
    pm = _dm(cfg, dm_name)
    lo, hi = pm.first_mode, pm.first_mode + pm.n_modes - 1
    bad = [j for j in configured if not lo <= j <= hi]
    if bad:
        raise ValueError(
            f"probe modes {bad} are not controlled modes of {dm_name} (modes {lo}…{hi})"
        )
    return tuple(int(j) for j in configured)


def probe_m2c(
    cfg: SystemConfig,
    dm_name: str,
    basis: ModalBasis | None,
    modes: Sequence[int],
) -> np.ndarray:
    """The M2C columns of ``modes`` (n_actuators, n_probes) [m per m RMS of mode], from
    ``basis`` (default :func:`~morfeo_calib.modes.planes.modal_basis` of the DM)."""
    b = modal_basis(cfg, _dm(cfg, dm_name)) if basis is None else basis
    if b.plane != dm_name:
        raise ValueError(f"basis of {b.plane!r} given for DM {dm_name!r}")
    idx = [int(j) - b.first_mode for j in modes]
    n = b.m2c.shape[1]
    bad = [j for j, i in zip(modes, idx, strict=True) if not 0 <= i < n]
    if bad:
        raise ValueError(
            f"probe modes {bad} are outside the basis of {dm_name} "
            f"(modes {b.first_mode}…{b.first_mode + n - 1})"
        )
    if len(set(idx)) != len(idx):
        raise ValueError(f"repeated probe modes {list(modes)}")
    return np.asarray(b.m2c[:, idx], dtype=float)
