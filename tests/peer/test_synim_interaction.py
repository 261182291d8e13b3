"""Peer cross-check of the interaction matrix against SynIM 2.0.0 (test-only extra).

Install: ``.venv/bin/pip install synim==2.0.0``. The mapping of geometry, units and
subaperture ordering between the two codes is documented in
:func:`bench.bench_interaction.synim_interaction_matrix`. Geometry: 10×10 subapertures on
an 8 m pupil with the ELT obstruction ratio and six 0.1 m spiders, valid at 50 %,
Gaussian IFs of coupling 0.3.

Criteria (issue 4): relative Frobenius norm ≤ 3 % against SynIM's default method at
8 px per subaperture (every valid subaperture), and ≤ 0.5 % on the fully illuminated
subapertures against SynIM at 32 px per subaperture.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

synim = pytest.importorskip("synim")

# the mapping lives with the benchmark, at the repository root (tests/peer is no package)
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from bench.bench_interaction import synim_interaction_matrix  # noqa: E402
from morfeo_calib.interaction.shack_hartmann import (  # noqa: E402
    subaperture_segments,
    zonal_interaction_matrix,
)
from morfeo_calib.modes.influence import GaussianInfluence  # noqa: E402
from morfeo_calib.optics.grids import square_grid_positions  # noqa: E402
from morfeo_calib.optics.misregistration import Misregistration, lenslet_to_plane  # noqa: E402
from morfeo_calib.optics.pupil import PupilGeometry  # noqa: E402
from morfeo_calib.sensors.lenslets import LensletGrid, valid_subapertures  # noqa: E402

pytestmark = pytest.mark.peer

ARCSEC = math.pi / (180 * 3600)
PUPIL = PupilGeometry(8.0, 0.283, 6, 0.1)
LGS = (45 * ARCSEC * math.cos(math.radians(30)), 45 * ARCSEC * math.sin(math.radians(30)))

CASES = {
    # name: (lenslet rotation [deg], DM grid radius [m], θ, range H, distance h, misreg)
    "ground_on_axis": (0.0, 4.0, (0.0, 0.0), math.inf, 0.0, None),
    "dm_10km_lgs_90km_off_axis": (0.0, 6.5, LGS, 90e3, 10e3, None),
    "ground_shift_rotation_magnification": (
        0.0,
        4.6,
        (0.0, 0.0),
        math.inf,
        0.0,
        Misregistration(
            shift_x_m=0.12, shift_y_m=-0.07, rotation_rad=math.radians(1.5), magnification=0.02
        ),
    ),
    "rotated_lenslets": (6.2, 4.6, (0.0, 0.0), math.inf, 0.0, None),
}


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.mark.parametrize("name", list(CASES))
def test_against_synim(name):
    rot, radius, theta, rng, dist, mis = CASES[name]
    grid = LensletGrid(10, 8.0, math.radians(rot))
    valid = valid_subapertures(grid, PUPIL)
    pos = square_grid_positions(radius, 0.8)
    g = GaussianInfluence(0.8, 0.3)
    seg = subaperture_segments(grid, PUPIL, valid)
    amap = lenslet_to_plane(grid, *theta, rng, dist, mis)
    ours = zonal_interaction_matrix(seg, amap, pos, g).toarray()
    lit = np.concatenate([seg.fully_lit, seg.fully_lit])
    s8 = synim_interaction_matrix(PUPIL, grid, valid, pos, g, 8, theta, rng, dist, mis)
    s32 = synim_interaction_matrix(PUPIL, grid, valid, pos, g, 32, theta, rng, dist, mis)
    assert s8.shape == ours.shape == (2 * seg.n_valid, len(pos))
    assert _rel(ours, s8) <= 0.03, _rel(ours, s8)
    assert _rel(ours[lit], s32[lit]) <= 0.005, _rel(ours[lit], s32[lit])
    # SynIM converges towards the closed form as its sampling refines
    assert _rel(ours, s32) < _rel(ours, s8)
