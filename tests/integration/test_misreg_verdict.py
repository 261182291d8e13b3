"""A SPRINT verdict an operator can trust: the cases an independent campaign found
accepted and applied are refused or stored invalid, with the reason; correct
measurements are not.

Measurements are the closed-form model at a true placement (mini, automatic probes),
with white noise of a stated RMS per probe where said. Cases (issue: "SPRINT estimates
safe to apply automatically"):

* 40 doubles of the HDF5 file overwritten (values up to 1e289): refused by the checksum;
  without a checksum, refused or invalid from the data themselves;
* one element at 1000 × the matrix RMS: invalid (an outlier beyond 8 σ), while the
  Huber down-weighting keeps the estimate itself close to the truth;
* one probe column of noise only: refused (no signal above its noise);
* an anamorphosis of 5 % and 8 % left out of the estimated parameters, noise 0.3 × RMS:
  invalid (χ²/dof beyond its limit);
* LGSWFS4's matrices labelled LGSWFS1: the estimate is invalid and names LGSWFS1;
* DM1 measured at 50° zenith, labelled 30°: invalid, naming DM1 and the elevation label;
* 20 seeds of noise 0.3 × RMS with a different noise per probe: every one valid.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.interaction.blocks import interaction_block, wfs_geometry
from morfeo_calib.misregistration.estimator import estimate_pair
from morfeo_calib.misregistration.measured_io import read_measured, write_measured
from morfeo_calib.misregistration.measurement import BadMeasurement, MeasuredInteraction
from morfeo_calib.misregistration.probes import probe_m2c, probe_modes
from morfeo_calib.misregistration.product import estimate_all
from morfeo_calib.modes.planes import modal_basis, plane_models
from morfeo_calib.optics.misregistration import Misregistration
from tests.unit.misregistration.test_measured_io import corrupt_doubles

Z = 30.0
TRUE = {
    "M4": Misregistration(shift_x_m=0.24, shift_y_m=-0.1, rotation_rad=math.radians(0.5)),
    "DM2": Misregistration(shift_x_m=-0.2, rotation_rad=math.radians(0.3)),
    "DM1": Misregistration(shift_y_m=0.3, magnification=0.01),
}


@pytest.fixture(scope="module")
def bases(mini_cfg):
    planes = plane_models(mini_cfg)
    return {d: modal_basis(mini_cfg, planes[d]) for d in TRUE}


def _matrix(cfg, bases, wfs, dm, true, zenith=Z):
    plane = plane_models(cfg)[dm]
    p2c = probe_m2c(cfg, dm, bases[dm], probe_modes(cfg, dm))
    geom = wfs_geometry(cfg, wfs, zenith)
    return np.asarray(interaction_block(cfg, geom, plane, misregistration=true).zonal @ p2c)


def _measured(cfg, bases, wfs, dm, true=None, *, noise=0.0, seed=0, zenith=Z, label=None):
    m = _matrix(cfg, bases, wfs, dm, TRUE[dm] if true is None else true, zenith)
    rms = float(np.sqrt(np.mean(m**2)))
    n = m.shape[1]
    sigma = noise * rms * (np.linspace(0.5, 1.5, n) if np.ndim(noise) == 0 else 1.0)
    rng = np.random.default_rng(seed)
    m = m + rng.standard_normal(m.shape) * sigma[None, :]
    return MeasuredInteraction(
        label or wfs, dm, probe_modes(cfg, dm), m, Z, sigma if noise else None
    )


def _clean(cfg, bases, dm="M4"):
    return _measured(cfg, bases, "LGSWFS1", dm)


def test_corrupted_doubles_are_refused(mini_cfg, bases, tmp_path):
    meas = _clean(mini_cfg, bases)
    path = write_measured(tmp_path / "m.h5", [meas])
    corrupt_doubles(path, "LGSWFS1/M4/matrix", 40)
    with pytest.raises(BadMeasurement, match="checksum mismatch"):
        read_measured(path)
    import h5py

    with h5py.File(path, "r+") as fh:  # the same file from a writer without checksums
        del fh["LGSWFS1/M4/matrix"].attrs["sha256"]
    (bad,) = read_measured(path)
    try:
        est = estimate_pair(mini_cfg, bad, basis=bases["M4"])
    except BadMeasurement as exc:
        assert "LGSWFS1/M4" in str(exc)
    else:
        assert not est.valid and "beyond 8 σ" in est.reason, est.reason


def test_one_element_at_1000_rms_is_invalid_and_down_weighted(mini_cfg, bases):
    meas = _measured(mini_cfg, bases, "LGSWFS1", "M4", noise=0.05)
    m = meas.matrix.copy()
    m[40, 7] = 1000.0 * float(np.sqrt(np.mean(m**2)))
    spiky = MeasuredInteraction(meas.wfs, meas.dm, meas.probe_modes, m, Z, meas.noise_rms)
    est = estimate_pair(mini_cfg, spiky, basis=bases["M4"])
    assert not est.valid and est.outliers == 1
    assert "1 measured element(s) beyond 8 σ" in est.reason
    assert f"slope 40 of probe mode {meas.probe_modes[7]}" in est.reason
    ref = estimate_pair(mini_cfg, meas, basis=bases["M4"])
    assert ref.valid
    z = (est.values - ref.values) / ref.std  # the robust fit is not dragged by the spike
    assert np.max(np.abs(z)) < 1.0, z


def test_a_probe_column_of_noise_only_is_refused(mini_cfg, bases):
    meas = _measured(mini_cfg, bases, "LGSWFS1", "M4", noise=0.3, seed=2)
    sigma = meas.noise_per_probe()
    m = meas.matrix.copy()
    for seed in range(4):
        m[:, 5] = np.random.default_rng(10 + seed).standard_normal(m.shape[0]) * sigma[5]
        bad = MeasuredInteraction(meas.wfs, meas.dm, meas.probe_modes, m, Z, sigma)
        with pytest.raises(BadMeasurement, match=rf"probe\(s\) \[{meas.probe_modes[5]}\] carry no"):
            estimate_pair(mini_cfg, bad, basis=bases["M4"])


@pytest.mark.parametrize("anamorphosis", [0.05, 0.08])
def test_an_unfitted_anamorphosis_is_invalid(mini_cfg, bases, anamorphosis):
    true = TRUE["M4"].with_(anamorphosis_0=anamorphosis)
    meas = _measured(mini_cfg, bases, "LGSWFS1", "M4", true, noise=0.3, seed=1)
    est = estimate_pair(mini_cfg, meas, basis=bases["M4"])
    assert not est.valid and est.chi2_per_dof > est.chi2_limit
    assert "χ²/dof" in est.reason and "anamorphosis" in est.reason


@pytest.mark.slow
def test_correct_measurements_with_per_probe_noise_are_not_refused(mini_cfg, bases):
    """20 seeds, σ_j = 0.3 × RMS × (0.5 … 1.5) across the probes, M4 at 0.08 pitch (so
    that one estimate is ~2 s): all valid, errors consistent with the reported σ."""
    true = Misregistration(shift_x_m=0.05, shift_y_m=-0.03, rotation_rad=math.radians(0.2))
    truth = np.array([0.05, -0.03, math.radians(0.2), 0.0])
    z = []
    for seed in range(20):
        meas = _measured(mini_cfg, bases, "LGSWFS1", "M4", true, noise=0.3, seed=100 + seed)
        est = estimate_pair(mini_cfg, meas, basis=bases["M4"])
        assert est.valid, (seed, est.reason)
        assert est.chi2_per_dof <= est.chi2_limit and est.outliers == 0
        assert np.min(est.probe_snr) > mini_cfg.misregistration.min_probe_snr
        z.append((est.values - truth) / est.std)
    z = np.array(z)
    assert np.max(np.abs(z)) < 4.5
    assert np.all(np.abs(z.mean(axis=0)) < 3.0 / math.sqrt(len(z)))


def test_a_wrong_wfs_label_is_named(mini_cfg, bases):
    """LGSWFS4's matrices (its footprints at 210°) filed as LGSWFS1 (30°). On M4 (600 m)
    the footprints are 0.33 pitch apart: the pair fits, the pairs disagree, and leaving
    LGSWFS1 out makes the others agree. On DM1 (17.5 km) they are 7.6 m apart: the
    matrix does not correlate with LGSWFS1's model and is refused outright."""
    meas = [_measured(mini_cfg, bases, w, "M4") for w in ("LGSWFS2", "LGSWFS3", "LGSWFS5")]
    meas.append(_measured(mini_cfg, bases, "LGSWFS4", "M4", label="LGSWFS1"))
    out = estimate_all(mini_cfg, meas, bases=bases)
    assert not out.valid
    assert all(p.valid for p in out.pairs)
    (reason,) = out.reasons
    assert "pair estimates inconsistent" in reason
    assert "WFS LGSWFS1 does not fit the others" in reason and "wrong WFS label" in reason
    far = _measured(mini_cfg, bases, "LGSWFS4", "DM1", label="LGSWFS1")
    with pytest.raises(BadMeasurement, match="LGSWFS1/DM1: correlation with the model"):
        estimate_pair(mini_cfg, far, basis=bases["DM1"])


def test_a_wrong_elevation_label_is_named(mini_cfg, bases):
    """DM1 measured at 50° zenith, every file labelled 30°: the cone of each LGS is
    shorter in the model, DM1's footprints are scaled about their centres; each pair
    fits (a magnification and a shift), the shifts follow the footprint centres."""
    meas = [
        _measured(mini_cfg, bases, w, "DM1", zenith=50.0) for w in ("LGSWFS1", "LGSWFS3", "LGSWFS5")
    ]
    meas += [_measured(mini_cfg, bases, w, "M4") for w in ("LGSWFS1", "LGSWFS3", "LGSWFS5")]
    out = estimate_all(mini_cfg, meas, bases=bases)
    assert not out.valid
    text = "; ".join(out.reasons)
    assert "the pairs of DM1 disagree" in text, text
    assert "wrong elevation label" in text and "(30°)" in text, text
    assert "the pairs of M4" not in text
