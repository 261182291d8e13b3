"""The ESO 35-layer profile compressed onto the 10 MORFEO layers (zenith 30° and 60°)."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.atmosphere.profile import combined_r0, compress_profile, layer_r0
from morfeo_calib.config import derived


@pytest.mark.parametrize("zenith", [0.0, 30.0, 60.0])
def test_eso_profile_moments_with_a_layer_covering_the_top(morfeo_cfg, zenith):
    atm = morfeo_cfg.atmosphere
    airmass = derived.airmass(morfeo_cfg, zenith)
    layers = [ly.distance_m for ly in morfeo_cfg.reconstruction]
    # add a top layer beyond the highest profile layer: both moments are then conserved
    layers_plus = layers + [max(atm.heights_m) * airmass + 1.0]
    cp = compress_profile(atm.heights_m, atm.cn2_fractions, layers_plus, airmass)
    assert cp.clamped_fraction == 0.0
    assert cp.total == pytest.approx(sum(atm.cn2_fractions), rel=1e-13)
    assert cp.mean_distance_m == pytest.approx(cp.source_mean_distance_m, rel=1e-12)
    r0 = derived.r0_los_m(morfeo_cfg, zenith)
    assert combined_r0(layer_r0(r0, cp.fractions)) == pytest.approx(r0, rel=1e-13)
    # the lower half of the atmosphere dominates the ESO median profile
    assert np.sum(cp.fractions[:3]) > 0.6 * cp.total
