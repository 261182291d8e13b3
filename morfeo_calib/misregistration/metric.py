"""How far apart two mis-registrations of a DM are, in units of its actuator pitch.

The measure is the one the configuration's thresholds are written in
(``misregistration.*_pitch``): the largest displacement, over the DM's actuators inside its
meta-pupil, between where an actuator appears under ``a`` and where it appears under ``b``
(:meth:`~morfeo_calib.optics.misregistration.Misregistration.dm_to_beam`), divided by the
DM's pitch (``dms[].pitch_m``). A shift of ``s`` metres is ``s / pitch``; a rotation
``ρ`` [rad] is about ``ρ · r_max / pitch`` and a magnification ``m`` about
``m · r_max / pitch``, with ``r_max`` the radius of the outermost actuator inside the
meta-pupil. Both maps are affine, so the largest displacement over the actuators is exact
(no sampling of the DM plane is involved).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from morfeo_calib.config.models import SystemConfig
from morfeo_calib.misregistration.parameters import vector, with_vector
from morfeo_calib.modes.planes import PlaneModel, plane_models
from morfeo_calib.optics.misregistration import Misregistration


@dataclass(frozen=True, eq=False)
class DMFrame:
    """What the metric needs of one DM: its pitch [m] and its actuators inside the meta-pupil
    (positions (n, 2) [m], DM frame)."""

    name: str
    pitch_m: float
    actuators: np.ndarray

    def displacement_pitch(self, a: Misregistration, b: Misregistration) -> float:
        """Largest ``|F_a(x) − F_b(x)|`` over the actuators, in pitch (module docstring)."""
        d = a.dm_to_beam()(self.actuators) - b.dm_to_beam()(self.actuators)
        return float(np.max(np.hypot(d[:, 0], d[:, 1]))) / self.pitch_m

    def pitch_std(self, names: Sequence[str], pitch: Mapping[Any, float] | float) -> np.ndarray:
        """SI standard deviations of the parameters ``names`` that each move the DM by
        ``pitch`` [pitch] (a number, or one per name; a name not given: 0): shifts
        ``b·pitch_m`` [m], rotation, magnification and anamorphoses ``b·pitch_m / r_max``
        (``r_max`` the radius of the outermost actuator inside the meta-pupil)."""
        r_max = float(np.max(np.hypot(self.actuators[:, 0], self.actuators[:, 1])))
        out = []
        for n in names:
            b = float(pitch) if isinstance(pitch, int | float) else float(pitch.get(n, 0.0))
            d = b * self.pitch_m
            out.append(d if n.startswith("shift") else d / r_max)
        return np.array(out, dtype=float)

    def step_pitch(
        self, base: Misregistration, names: Sequence[str], step: Sequence[float]
    ) -> float:
        """Displacement [pitch] caused by adding the parameter step ``step`` (SI, over the
        configuration names ``names``, e.g. ``("shift_x", "rotation")``) to ``base``."""
        v = vector(base, names) + np.asarray(step, dtype=float)
        return self.displacement_pitch(with_vector(base, names, v), base)


def dm_frame(cfg: SystemConfig, dm: str | PlaneModel) -> DMFrame:
    """The :class:`DMFrame` of the DM ``dm`` (a name or its :class:`PlaneModel`)."""
    pm = dm if isinstance(dm, PlaneModel) else plane_models(cfg).get(dm)
    pitches = {d.name: d.pitch_m for d in cfg.dms}
    if pm is None or pm.kind != "dm" or pm.name not in pitches:
        raise KeyError(f"no DM named {dm!r}; known: {sorted(pitches)}")
    pos = np.asarray(pm.positions, dtype=float)
    inside = np.hypot(pos[:, 0], pos[:, 1]) <= 0.5 * pm.metapupil_m * (1.0 + 1e-9)
    if not inside.any():  # degenerate layout: fall back on every actuator
        inside[:] = True
    return DMFrame(pm.name, float(pitches[pm.name]), pos[inside])


def displacement_pitch(
    cfg: SystemConfig, dm_name: str, a: Misregistration, b: Misregistration
) -> float:
    """Largest displacement between the actuators of ``dm_name`` (inside its meta-pupil) as
    they appear under ``a`` and under ``b``, ``max |F_a(x) − F_b(x)|``, in units of the DM
    pitch (dimensionless; module docstring)."""
    return dm_frame(cfg, dm_name).displacement_pitch(a, b)


def step_pitch(
    cfg: SystemConfig,
    dm_name: str,
    base: Misregistration,
    names: Sequence[str],
    step: Sequence[float],
) -> float:
    """Displacement [pitch] of the parameter-vector step ``step`` (SI, over the configuration
    names ``names``) taken from ``base``: ``displacement_pitch(base + step, base)``."""
    return dm_frame(cfg, dm_name).step_pitch(base, names, step)
