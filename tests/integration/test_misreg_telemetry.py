"""SPRINT from probe telemetry: sinusoidal probes on M4 under turbulence, through the CLI.

The runner's independent model (turbulence on, WFS noise on, M4 truly shifted by
0.3 subaperture and rotated by 0.5°) records 8 s of LGSWFS1 frames at 500 Hz while each
of M4's 20 automatic probe modes oscillates at its own frequency (31–75 Hz, chosen clear
of each other's harmonics). What reaches the WFS is the commanded probe through a
2.5-frame delay and a gain of 0.7 — the complex scalar per frequency a closed loop's
rejection and latency multiply a probe by; at 54 Hz and above its phase exceeds 90°, so
the demodulated columns come out with the wrong sign and the estimator must take the
signs from its model. The record is written in the telemetry layout of
:mod:`morfeo_calib.misregistration.measured_io` and handed to ``misreg estimate``.

Measured (seed 1): shift 0.24003 m for 0.24 m, rotation 0.520° for 0.5° (the runner's
own sampling bias, ~0.02°, see tests/physics/test_sprint_recovery.py), magnification
0.055 % for 0.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from morfeo_calib.config import load_config
from morfeo_calib.misregistration.demodulation import choose_probe_frequencies
from morfeo_calib.misregistration.measured_io import write_telemetry
from morfeo_calib.misregistration.probes import probe_m2c, probe_modes
from morfeo_calib.products.store import Store
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.propagation import Misregistration
from tests.conftest import MINI
from tests.integration.test_cli_config import run

RATE_HZ, N_FRAMES = 500.0, 4000
SHIFT_M, ROT_DEG = 0.24, 0.5


def test_estimate_from_probe_telemetry_under_turbulence(tmp_path):
    cfg = load_config(MINI)
    true = Misregistration(shift_x_m=SHIFT_M, rotation_rad=math.radians(ROT_DEG))
    opt = RunnerOptions(duration_s=N_FRAMES / RATE_HZ + 0.1, dm_misregistration={"M4": true})
    pm = PhysicalModel(cfg, zenith_angle_deg=30.0, seed=1, options=opt)
    modes = probe_modes(cfg, "M4")
    shapes = probe_m2c(cfg, "M4", None, modes)
    freqs = choose_probe_frequencies(len(modes), N_FRAMES, RATE_HZ, 31.0, 240.0, 1.9)
    t = np.arange(N_FRAMES) / RATE_HZ
    amp = 300e-9  # m RMS of mode
    commands = amp * np.sin(2 * np.pi * np.outer(t, freqs))
    seen = 0.7 * amp * np.sin(2 * np.pi * np.outer(t - 2.5 / RATE_HZ, freqs))
    cols, rows = pm.command_slices["M4"], pm.slope_slices["LGSWFS1"]
    full = np.zeros(pm.n_commands)
    slopes = np.empty((N_FRAMES, rows.stop - rows.start))
    for i in range(N_FRAMES):
        full[cols] = shapes @ seen[i]
        slopes[i] = pm.measure(t[i], full)[rows]

    path = tmp_path / "telemetry.h5"
    write_telemetry(
        path, "LGSWFS1", "M4", slopes=slopes, commands=commands, frame_rate_hz=RATE_HZ,
        frequencies_hz=freqs, probe_modes=modes, zenith_angle_deg=30.0,
    )  # fmt: skip
    store = tmp_path / "store"
    r = run(
        "misreg", "estimate", "--config", str(MINI), "--store", str(store),
        "--measured", str(path),
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    (entry,) = Store(store).entries("misregistration")
    m4 = Store(store).read(entry.key).metadata["dms"]["M4"]
    assert m4["shift_x_m"] == pytest.approx(SHIFT_M, abs=0.005 * 0.8)
    assert abs(m4["shift_y_m"]) < 0.005 * 0.8
    assert math.degrees(m4["rotation_rad"]) == pytest.approx(ROT_DEG, abs=0.05)
    assert abs(m4["magnification"]) < 2e-3
