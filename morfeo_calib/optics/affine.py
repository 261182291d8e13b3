"""The symmetric part of a small 2-D affine map, shared by the DM mis-registration
(:mod:`~morfeo_calib.optics.misregistration`) and the WFS pupil image
(:mod:`~morfeo_calib.sensors.lenslets`).

Dimensionless parameters: ``magnification`` m (isotropic), ``anamorphosis_0`` a₀ (stretch
along x, squeeze along y) and ``anamorphosis_45`` a₄₅ (the same along the diagonals):
S = [[1 + m + a₀, a₄₅], [a₄₅, 1 + m − a₀]].
"""

from __future__ import annotations

import numpy as np


def symmetric_stretch(
    magnification: float, anamorphosis_0: float, anamorphosis_45: float
) -> np.ndarray:
    """``S`` (2×2, dimensionless) of the module docstring."""
    g = 1.0 + magnification
    return np.array(
        [
            [g + anamorphosis_0, anamorphosis_45],
            [anamorphosis_45, g - anamorphosis_0],
        ]
    )
