"""LGS-only disturbances of the gate: uplink jitter in each LGS's tip/tilt span only,
a linear differential sodium ramp, both invisible to a command matrix with F_TTF."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.runner.algebraic_checks import runner_ttf_signatures
from morfeo_calib.runner.lgs_disturbances import LGSDisturbance
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.units import ARCSEC


@pytest.fixture(scope="module")
def pm(mini_cfg):
    return PhysicalModel(mini_cfg, options=RunnerOptions(duration_s=0.02, subharmonic_levels=0))


def _rows(pm):
    lgs = [s.name for s in pm.wfs if s.kind == "lgs"]
    return lgs, np.concatenate(
        [np.arange(pm.slope_slices[n].start, pm.slope_slices[n].stop) for n in lgs]
    )


def test_jitter_is_tip_tilt_of_each_lgs_with_the_configured_rms(pm):
    dist = LGSDisturbance(pm, 100, jitter_rms_arcsec=0.05, sodium_differential_m=0.0, seed=3)
    lgs, rows = _rows(pm)
    frames = np.array([dist(k) for k in range(400)])
    for n in lgs:
        sig = runner_ttf_signatures(pm, n)[rows][:, :2]
        coef, res, *_ = np.linalg.lstsq(sig, frames.T, rcond=None)
        assert np.allclose(sig @ coef, frames.T * (np.linalg.norm(sig, axis=1) > 0)[:, None])
        # per-axis RMS of the jitter (1 rad of tip is a unit x slope): 0.05″ ± sampling
        assert np.std(coef, axis=1) == pytest.approx([0.05 * ARCSEC] * 2, rel=0.15)
    a = LGSDisturbance(pm, 100, jitter_rms_arcsec=0.05, sodium_differential_m=0.0, seed=3)
    np.testing.assert_array_equal(
        a(0), LGSDisturbance(pm, 100, jitter_rms_arcsec=0.05, sodium_differential_m=0.0, seed=3)(0)
    )


def test_sodium_ramp_is_differential_and_linear(pm):
    dist = LGSDisturbance(pm, 200, jitter_rms_arcsec=0.0, sodium_differential_m=10.0)
    assert dist(0) is None
    end = dist.altitude_errors_m(200)
    v = np.array(list(end.values()))
    assert v.max() - v.min() == pytest.approx(10.0) and v.sum() == pytest.approx(0.0)
    half = dist.altitude_errors_m(100)
    np.testing.assert_allclose(list(half.values()), v / 2)
    dist(200)
    for s in pm.wfs:
        if s.kind == "lgs":
            assert s.sodium_range_error_m == pytest.approx(end[s.name] * s.airmass)
    pm.set_sodium_altitude_error(0.0)
