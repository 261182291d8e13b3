"""Windshake / vibration tip-tilt series against their PSD (issue 31).

Independent truth: the PSD integrals by adaptive quadrature (scipy.integrate.quad) and
the series' PSD estimated by Welch's method (scipy.signal.welch), compared band by band.
"""

from __future__ import annotations

import math

import h5py
import numpy as np
import pytest
from scipy import integrate, signal

from morfeo_calib.config import derived
from morfeo_calib.runner.windshake import (
    PSDFileError,
    TabulatedPSD,
    VibrationLine,
    WindshakeModel,
    read_psd,
    tip_tilt_series,
    zernike_tilt_angle,
)
from morfeo_calib.units import ARCSEC

RATE = 500.0
MAS = 1e-3 * ARCSEC


def _quad(psd, axis, lo, hi):
    pts = [p for p in (0.5, 1.0, 5.0, 20.0) if lo < p < hi]
    return integrate.quad(lambda f: psd(np.array([f]))[0, axis], lo, hi, points=pts or None,
                          limit=400)[0]  # fmt: skip


def _bands(lo, hi, per_decade=4):
    e = np.geomspace(lo, hi, int(round(per_decade * math.log10(hi / lo))) + 1)
    return list(zip(e[:-1], e[1:], strict=True))


def _welch_band(f, p, lo, hi):
    m = (f >= lo) & (f < hi)
    return float(np.sum(p[m]) * (f[1] - f[0]))


def test_seed_model_rms_corner_and_energy_below_one_hertz():
    d = 38.5
    m = WindshakeModel.seed(d)
    per_axis = zernike_tilt_angle(10e-6 / math.sqrt(2), d)
    assert m.rms_rad == (per_axis, per_axis)
    assert per_axis / MAS == pytest.approx(151.5, rel=0.01)  # 4a/D
    total = _quad(m, 0, 0.0, 100.0) + _quad(m, 0, 100.0, np.inf)
    assert total == pytest.approx(per_axis**2, rel=1e-6)
    assert _quad(m, 0, 0.0, 1.0) / total > 0.95  # "most of its energy below about 1 Hz"


@pytest.mark.parametrize("seed", [1, 2])
def test_series_rms_is_the_psd_integral_and_welch_matches_the_psd(seed):
    m = WindshakeModel((150 * MAS, 100 * MAS))
    n = 2**17  # 262 s at 500 Hz
    x = tip_tilt_series(m, n, RATE, seed, length_factor=1)
    assert x.shape == (n, 2)
    df = RATE / n
    for axis in range(2):
        resolved = _quad(m, axis, df / 2, RATE / 2)  # the record's bins
        assert np.var(x[:, axis]) == pytest.approx(resolved, rel=0.01)
    f, p = signal.welch(x, fs=RATE, nperseg=2**14, axis=0)
    for lo, hi in _bands(0.2, 240.0):
        for axis in range(2):
            want = _quad(m, axis, lo, hi)
            assert _welch_band(f, p[:, axis], lo, hi) == pytest.approx(want, rel=0.10), (lo, hi)


def test_a_vibration_line_carries_its_rms_on_its_mode_only():
    base = WindshakeModel((20 * MAS, 20 * MAS))
    line = VibrationLine(frequency_hz=12.3, rms_rad=5 * MAS, mode="tilt")
    n = 2**16
    x0 = tip_tilt_series(base, n, RATE, 3)
    x1 = tip_tilt_series(base, n, RATE, 3, lines=[line])
    np.testing.assert_array_equal(x1[:, 0], x0[:, 0])
    d = x1[:, 1] - x0[:, 1]
    assert np.std(d) == pytest.approx(5 * MAS, rel=0.01)
    f, p = signal.welch(x1, fs=RATE, nperseg=2**13, axis=0)
    around = _welch_band(f, p[:, 1], 11.0, 13.5) - _quad(base, 1, 11.0, 13.5)
    assert around == pytest.approx((5 * MAS) ** 2, rel=0.1)


def test_seeded_and_reproducible():
    m = WindshakeModel((1e-7, 1e-7))
    a = tip_tilt_series(m, 4096, RATE, 7)
    np.testing.assert_array_equal(a, tip_tilt_series(m, 4096, RATE, 7))
    assert not np.allclose(a, tip_tilt_series(m, 4096, RATE, 8))


def _write_csv(path, f, tip, tilt):
    lines = ["# windshake test table", "frequency [Hz], tip [mas2/Hz], tilt [mas2/Hz]"]
    lines += [f"{a:.17g},{b:.17g},{c:.17g}" for a, b, c in zip(f, tip, tilt, strict=True)]
    path.write_text("\n".join(lines) + "\n")


def test_tabulated_psd_files_round_trip_and_drive_the_series(tmp_path):
    f = np.geomspace(0.01, 250.0, 200)
    ref = WindshakeModel((80 * MAS, 40 * MAS))
    s = ref(f) / MAS**2  # mas²/Hz
    _write_csv(tmp_path / "ws.csv", f, s[:, 0], s[:, 1])
    with h5py.File(tmp_path / "ws.h5", "w") as h:
        h["frequency"] = f
        h["frequency"].attrs["units"] = "Hz"
        h["psd"] = s * MAS**2 / ARCSEC**2
        h["psd"].attrs["units"] = "arcsec2/Hz"
    from astropy.io import fits

    cols = [
        fits.Column("FREQUENCY", "D", unit="Hz", array=f),
        fits.Column("TIP", "D", unit="mas2/Hz", array=s[:, 0]),
        fits.Column("TILT", "D", unit="mas2/Hz", array=s[:, 1]),
    ]
    fits.BinTableHDU.from_columns(cols).writeto(tmp_path / "ws.fits")
    for name in ("ws.csv", "ws.h5", "ws.fits"):
        t = read_psd(tmp_path / name)
        np.testing.assert_allclose(t.psd, ref(f), rtol=1e-12)
        mid = np.sqrt(f[:-1] * f[1:])  # log-log interpolation of a smooth table
        np.testing.assert_allclose(t(mid), ref(mid), rtol=2e-3)
    t = read_psd(tmp_path / "ws.csv")
    x = tip_tilt_series(t, 2**17, RATE, 5, length_factor=1)
    for axis in range(2):
        assert np.var(x[:, axis]) == pytest.approx(_quad(t, axis, RATE / 2**18, 250.0), rel=0.01)


def test_bad_psd_files_are_refused_with_a_reason(tmp_path):
    assert PSDFileError("x").exit_code == 2
    f = np.array([0.1, 1.0, 10.0])
    _write_csv(tmp_path / "ok.csv", f, f, f)
    (tmp_path / "nounit.csv").write_text("frequency,tip,tilt\n0.1,1,1\n1,1,1\n")
    with pytest.raises(PSDFileError, match="no \\[unit\\]"):
        read_psd(tmp_path / "nounit.csv")
    (tmp_path / "unit.csv").write_text("frequency [Hz],psd [m2/Hz]\n0.1,1\n1,1\n")
    with pytest.raises(PSDFileError, match="PSD unit"):
        read_psd(tmp_path / "unit.csv")
    (tmp_path / "order.csv").write_text("frequency [Hz],psd [rad2/Hz]\n1,1\n0.1,1\n")
    with pytest.raises(PSDFileError, match="strictly increasing"):
        read_psd(tmp_path / "order.csv")
    (tmp_path / "neg.csv").write_text("frequency [Hz],psd [rad2/Hz]\n0.1,1\n1,-1\n")
    with pytest.raises(PSDFileError, match="non-negative"):
        read_psd(tmp_path / "neg.csv")
    with pytest.raises(PSDFileError, match="unknown format"):
        (tmp_path / "ws.txt").write_text("x")
        read_psd(tmp_path / "ws.txt")
    assert read_psd(tmp_path / "ok.csv").psd.shape == (3, 2)
    with pytest.raises(PSDFileError, match="does not exist"):
        read_psd(tmp_path / "missing.csv")
    with pytest.raises(ValueError, match="strictly increasing"):
        TabulatedPSD(np.array([1.0, 1.0]), np.array([1.0, 1.0]))
    with pytest.raises(ValueError, match="mode"):
        VibrationLine(10.0, 1e-7, "focus")  # type: ignore[arg-type]


@pytest.mark.slow
def test_the_runner_sees_the_windshake_in_every_sensor_and_the_science(mini_cfg):
    """On the lowest layer, a field-uniform tilt: every NGS slope (the runner's own SH
    model) carries the injected angle at its time, along its lenslet axes (an LGS beam
    would see a tilt above the ground compressed by its cone)."""
    from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
    from morfeo_calib.runner.windshake import add_windshake

    pm = PhysicalModel(mini_cfg, seed=0, options=RunnerOptions(duration_s=0.02))
    calm = PhysicalModel(mini_cfg, seed=0, options=RunnerOptions(duration_s=0.02))
    series = np.array([[0.0, 0.0], [0.0, 0.0], [50 * MAS, -20 * MAS]])
    add_windshake(pm, series, RATE)
    assert [s.layer.height_m for s in pm.screens] == [s.layer.height_m for s in calm.screens]
    t = 2 / RATE
    np.testing.assert_array_equal(pm.geometric_slopes(0.0), calm.geometric_slopes(0.0))
    d = pm.geometric_slopes(t) - calm.geometric_slopes(t)
    layer = min(s.layer.height_m for s in calm.screens)
    for w in mini_cfg.wfs:
        sl = d[pm.slope_slices[w.name]]
        n = sl.size // 2
        # an LGS beam crosses the layer compressed by 1 − h/H: a tilt scaled by it
        k = 1.0 - layer / derived.lgs_range_m(mini_cfg) if w.kind == "lgs" else 1.0
        rho = math.radians(w.lenslet_rotation_deg)  # slopes along the lenslet axes
        tx, ty = 50 * MAS, -20 * MAS
        u = k * (math.cos(rho) * tx + math.sin(rho) * ty)
        v = k * (-math.sin(rho) * tx + math.cos(rho) * ty)
        np.testing.assert_allclose(sl[:n], u, rtol=1e-6)
        np.testing.assert_allclose(sl[n:], v, rtol=1e-6)
