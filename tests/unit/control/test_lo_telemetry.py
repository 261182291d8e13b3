"""LO telemetry: layout round trip, checksums, refusals with named reasons, per-mode gains."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from morfeo_calib.control.lo_gain import optimal_gain
from morfeo_calib.control.lo_telemetry import (
    LOTelemetry,
    TelemetryRefused,
    check_telemetry,
    controller_tf,
    optimise_modes,
    read_lo_telemetry,
    write_lo_telemetry,
)
from morfeo_calib.control.simulate import simulate_closed_loop
from morfeo_calib.runner.windshake import WindshakeModel, tip_tilt_series
from morfeo_calib.units import ARCSEC

MAS = 1e-3 * ARCSEC
RATE = 500.0
SPEC = {"kind": "iir", "gain": 0.4, "zeros": [0.85, 0.45], "poles": [1.0, 0.995]}


@pytest.fixture(scope="module")
def record():
    ws = WindshakeModel((150 * MAS, 100 * MAS))
    x = tip_tilt_series(ws, 2**14, RATE, 11)
    n = np.random.default_rng(11).normal(0.0, 1.0 * MAS, x.shape)
    run = simulate_closed_loop(controller_tf(SPEC), 2.0, x, n)
    tel = LOTelemetry(
        configuration="mini",
        rate_hz=RATE,
        delay_frames=2.0,
        controller=SPEC,
        modes=("tip", "tilt"),
        units=("rad", "rad"),
        residual=run.measurement,
        command=run.command,
    )
    return ws, tel


def test_round_trip_and_checks_pass(record, tmp_path):
    _, tel = record
    p = write_lo_telemetry(tmp_path / "lo.h5", tel)
    back = read_lo_telemetry(p)
    np.testing.assert_array_equal(back.residual, tel.residual)
    np.testing.assert_array_equal(back.command, tel.command)
    assert (back.modes, back.units, back.controller) == (tel.modes, tel.units, tel.controller)
    check_telemetry(back, configuration="mini", rate_hz=RATE)


def test_per_mode_gains_are_the_optimum_for_the_true_psd(record):
    ws, tel = record
    out = optimise_modes(tel, s_max=2.0)
    f = np.linspace(0.0, RATE / 2, 4097)
    ctrl = controller_tf(SPEC)
    sn = (1.0 * MAS) ** 2 / (RATE / 2)
    for i, mode in enumerate(("tip", "tilt")):
        choice, _, _ = out[mode]
        true = optimal_gain(ctrl, 2.0, RATE, f, ws(f)[:, i], sn, 2.0)
        assert choice.noise_variance == pytest.approx((1.0 * MAS) ** 2, rel=0.1)
        assert choice.gain == pytest.approx(true.gain, rel=0.1)
        assert choice.sensitivity_peak < 2.0


def _refused(tel, reason, **kw):
    args = {"configuration": "mini", "rate_hz": RATE, **kw}
    with pytest.raises(TelemetryRefused) as exc:
        check_telemetry(tel, **args)
    assert exc.value.reason == reason and exc.value.exit_code == 2
    assert f"({reason})" in str(exc.value)


def test_bad_telemetry_is_refused_with_its_reason(record):
    _, tel = record
    nan = tel.residual.copy()
    nan[100, 1] = np.nan
    _refused(dataclasses.replace(tel, residual=nan), "non_finite")
    _refused(tel, "configuration", configuration="morfeo")
    _refused(tel, "rate", rate_hz=1000.0)
    _refused(tel, "too_short", min_frequency_hz=0.1)  # 8 segments of 10 s: 40000 frames
    _refused(dataclasses.replace(tel, command=np.zeros_like(tel.command)), "loop_open")
    grow = tel.residual * np.exp(np.linspace(0, 3, tel.n_frames))[:, None]
    _refused(dataclasses.replace(tel, residual=grow), "diverging")
    lim = 0.5 * np.max(np.abs(tel.command[:, 0]))
    clipped = tel.command.copy()
    clipped[:, 0] = np.clip(clipped[:, 0], -lim, lim)
    _refused(dataclasses.replace(tel, command=clipped), "saturated")
    flags = np.zeros(tel.n_frames, bool)
    flags[:200] = True
    _refused(dataclasses.replace(tel, saturated=flags), "saturated")


def test_files_failing_layout_or_checksum_are_refused(record, tmp_path):
    _, tel = record
    p = write_lo_telemetry(tmp_path / "lo.h5", tel)
    with h5py.File(p, "r+") as f:
        f["command"][5, 0] += 1e-9
    with pytest.raises(TelemetryRefused, match="checksum"):
        read_lo_telemetry(p)
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["format"] = "something else"
    with pytest.raises(TelemetryRefused, match="layout"):
        read_lo_telemetry(tmp_path / "other.h5")
    with pytest.raises(TelemetryRefused, match="no such file"):
        read_lo_telemetry(tmp_path / "missing.h5")
