"""On-line SPRINT from closed-loop telemetry on the runner, iterated once.

The runner closes every loop on the mini products (turbulence and noise on) while its
M4 is truly shifted by 0.3 subaperture and rotated by 0.5°, which the products do not
know. Sinusoidal probes on M4's 20 automatic probe modes (200 nm RMS each, 170–195 Hz,
above the HO loop's bandwidth so that the loop rejects little of them) are injected at
the DM behind the controllers' back; 4 s of LGSWFS1 frames are demodulated (the loop's
rejection and delay multiply each column by one complex number, absorbed by the optical
gains and the model's sign) and SPRINT estimates M4's placement. The estimate is stored,
``build`` rebuilds the products with it, and a second closed-loop run refines it: the
cross-coupling of a loop running on wrong products biases the first estimate, the second
runs on nearly right ones.

Measured (seeds 1 and 2): first estimate 0.0038 subaperture / 0.038° off, second
0.0007 subaperture / 0.021° (the runner's own sampling bias in rotation, see
tests/physics/test_sprint_recovery.py), magnification 0.11 %.

Each pass builds the gate's stages (what the loop reads: ``GATE_STAGES``), the first on a
copy of the session's gate store (the same products, already built).
"""

from __future__ import annotations

import math
import shutil

import numpy as np

from morfeo_calib.misregistration.apply import effective_config
from morfeo_calib.misregistration.demodulation import choose_probe_frequencies, demodulate
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.misregistration.probes import probe_m2c, probe_modes
from morfeo_calib.misregistration.product import estimate_all, to_product
from morfeo_calib.pipeline.build import elevation_nodes, plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.runner.loop import GATE_STAGES, load_products, run_loop
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions
from morfeo_calib.runner.propagation import Misregistration

RATE_HZ, N_FRAMES, ZENITH = 500.0, 2000, 30.0
SUBAP = 0.8  # m, = M4 pitch on mini
TRUE = Misregistration(shift_x_m=0.3 * SUBAP, rotation_rad=math.radians(0.5))


def _closed_loop_estimate(cfg, store, seed, modes, shapes, freqs):
    items = plan(cfg, default_graph(), store, GATE_STAGES, elevation_nodes(cfg))
    run_plan(cfg, items, store, make_executor(workers=2))
    products = load_products(cfg, store, 90.0 - ZENITH)
    opt = RunnerOptions(duration_s=N_FRAMES / RATE_HZ + 0.1, dm_misregistration={"M4": TRUE})
    pm = PhysicalModel(cfg, zenith_angle_deg=ZENITH, seed=seed, options=opt)
    t = np.arange(N_FRAMES) / RATE_HZ
    commands = 200e-9 * np.sin(2 * np.pi * np.outer(t, freqs))  # m RMS of mode
    cols = pm.command_slices["M4"]
    on_dm = np.zeros(pm.n_commands)

    def probe(k):
        on_dm[cols] = shapes @ commands[k]
        return on_dm

    rows = pm.slope_slices["LGSWFS1"]  # the first LGS: its frame leads the LGS slopes
    frames = np.zeros((N_FRAMES, rows.stop - rows.start))

    def record(k, s):
        frames[k] = s[: rows.stop - rows.start]

    result = run_loop(pm, products, N_FRAMES, probe=probe, on_measurement=record)
    assert not result.diverged
    matrix, noise = demodulate(frames, commands, RATE_HZ, freqs)
    meas = MeasuredInteraction(
        "LGSWFS1", "M4", modes, matrix, ZENITH, noise, "closed-loop telemetry", True
    )
    outcome = estimate_all(cfg, [meas])
    assert outcome.valid, outcome.reasons
    store.write(to_product(cfg, outcome, [meas], source="closed-loop telemetry"))
    return outcome.dm_estimates["M4"]


def test_sprint_on_closed_loop_telemetry_converges_in_two_passes(mini_cfg, gate_store, tmp_path):
    store = Store(shutil.copytree(gate_store.root, tmp_path / "store"))
    modes = probe_modes(mini_cfg, "M4")
    shapes = probe_m2c(mini_cfg, "M4", None, modes)
    freqs = choose_probe_frequencies(len(modes), N_FRAMES, RATE_HZ, 170.0, 245.0, 1.3)

    first = _closed_loop_estimate(mini_cfg, store, 1, modes, shapes, freqs)
    assert abs(first.shift_x_m - TRUE.shift_x_m) < 0.03 * SUBAP
    assert abs(first.shift_y_m) < 0.03 * SUBAP
    assert abs(math.degrees(first.rotation_rad - TRUE.rotation_rad)) < 0.1

    # one measurement pair cannot be cross-checked: unverified, applied only when accepted
    _, notes = effective_config(mini_cfg, store)
    assert not any(n.applied for n in notes) and "unverified" in notes[0].describe()
    cfg, notes = effective_config(mini_cfg, store, accept_unverified=True)  # build --accept-…
    assert [n.dm for n in notes if n.applied] == ["M4"]
    second = _closed_loop_estimate(cfg, store, 2, modes, shapes, freqs)
    assert abs(second.shift_x_m - TRUE.shift_x_m) < 0.005 * SUBAP
    assert abs(second.shift_y_m) < 0.005 * SUBAP
    assert abs(math.degrees(second.rotation_rad - TRUE.rotation_rad)) < 0.04
    assert abs(second.magnification) < 3e-3
