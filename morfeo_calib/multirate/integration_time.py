"""Baseline integration times of the LO and Ref NGS WFSs (seed Tables 2 and 3).

Each table column is an upper bound on the magnitude: a star of magnitude m uses the
first column whose bound is ≥ m, i.e. a magnitude between two columns takes the next
*fainter* column (H = 15.3 → the H = 16 column), and anything brighter than the first
column uses it (the seed's "≤ 14" / "≤ 17"; 1 ms is the brightest setting). A star
fainter than the last column has no baseline: :class:`IntegrationTimeError`.

Every time returned is checked to be an integer multiple or sub-multiple of the HO loop
cycle (nominal 2 ms, seed Sec. "Integration Time Optimization") with
:func:`morfeo_calib.config.validators.is_multiple_or_submultiple`.
"""

from __future__ import annotations

import math
from typing import Literal

from morfeo_calib.config.validators import is_multiple_or_submultiple
from morfeo_calib.errors import MorfeoError

#: Nominal HO loop cycle [s] (500 Hz).
HO_CYCLE_S = 2e-3
#: Magnitudes within this of a column bound count as that column.
MAGNITUDE_TOL = 1e-9

#: Seed Table 2: H-magnitude column bounds, and integration times [ms] per aperture.
LO_H_MAG_BOUNDS = (14.0, 15.0, 16.0, 17.0, 18.0, 19.0, 20.0)
LO_INTEGRATION_MS = {
    "full": (1.0, 1.0, 2.0, 2.0, 4.0, 4.0, 6.0),
    "2x2": (1.0, 2.0, 2.0, 4.0, 4.0, 6.0, 8.0),
}
#: Seed Table 3: R-magnitude column bounds and Ref WFS integration times [ms].
REF_R_MAG_BOUNDS = (17.0, 18.0, 19.0, 20.0, 21.0)
REF_INTEGRATION_MS = (10.0, 12.0, 24.0, 50.0, 72.0)


class IntegrationTimeError(MorfeoError, ValueError):
    """No baseline integration time: star too faint, or time incommensurate with HO."""


def _lookup(mag: float, bounds: tuple[float, ...], times_ms: tuple[float, ...], what: str):
    if not math.isfinite(mag):
        raise IntegrationTimeError(f"{what} magnitude must be finite, got {mag!r}")
    for bound, t in zip(bounds, times_ms, strict=True):
        if mag <= bound + MAGNITUDE_TOL:
            return t * 1e-3
    raise IntegrationTimeError(
        f"{what} = {mag:g} is fainter than the faintest tabulated star ({bounds[-1]:g}): "
        "no baseline integration time"
    )


def check_commensurate(t_s: float, ho_cycle_s: float = HO_CYCLE_S) -> float:
    """Return ``t_s`` if it is an integer multiple or sub-multiple of ``ho_cycle_s``."""
    if not (t_s > 0 and ho_cycle_s > 0):
        raise IntegrationTimeError("integration time and HO cycle must be positive")
    if not is_multiple_or_submultiple(t_s, ho_cycle_s):
        raise IntegrationTimeError(
            f"integration time {t_s * 1e3:g} ms is not an integer multiple or sub-multiple "
            f"of the HO cycle ({ho_cycle_s * 1e3:g} ms)"
        )
    return t_s


def lo_integration_time_s(
    h_mag: float,
    aperture: Literal["full", "2x2"] = "full",
    ho_cycle_s: float = HO_CYCLE_S,
) -> float:
    """LO WFS integration time [s] for an NGS of H magnitude ``h_mag`` (seed Table 2)."""
    if aperture not in LO_INTEGRATION_MS:
        raise IntegrationTimeError(
            f"unknown LO aperture {aperture!r}; known: {sorted(LO_INTEGRATION_MS)}"
        )
    t = _lookup(h_mag, LO_H_MAG_BOUNDS, LO_INTEGRATION_MS[aperture], "H")
    return check_commensurate(t, ho_cycle_s)


def ref_integration_time_s(r_mag: float, ho_cycle_s: float = HO_CYCLE_S) -> float:
    """Ref WFS integration time [s] for an NGS of R magnitude ``r_mag`` (seed Table 3)."""
    t = _lookup(r_mag, REF_R_MAG_BOUNDS, REF_INTEGRATION_MS, "R")
    return check_commensurate(t, ho_cycle_s)
