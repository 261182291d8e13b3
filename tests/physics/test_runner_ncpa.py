"""The NCPA chain on the runner (runner/ncpa_truth.py): the runner's truth carries the
configuration's LGS-path flexure and the Ref differential NCPA (mini.yaml's ``ncpa``
section), measured by its own Shack-Hartmann model. With the preset of a LUT built from
that model at an off-node condition (elevation 57°, derotation 100°, sodium 92 km,
asterism rotated by 12°) the science-path NCPA residual drops to ≤ 20 % of the
uncorrected one, and the Ref loop then removes most of the rest; without the preset's Ref
offsets it prints the Ref path's differential NCPA instead. TIQSA: a Ref loop 50× faster
than the Ref gain table's gain prints turbulence into the offsets; the table's gain keeps
it below ``ncpa.ref_gain.max_tiqsa_leak_nm``."""

from __future__ import annotations

import numpy as np

from morfeo_calib.ncpa.gain import gain_table, reconstructor_noise_gain
from morfeo_calib.ncpa.preset import make_preset
from morfeo_calib.ncpa.stage import build_lut
from morfeo_calib.runner.loop import run_loop
from morfeo_calib.runner.ncpa_truth import NCPACondition, ncpa_residuals, with_ref_gain
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

COND = NCPACondition(
    elevation_deg=57.0, derotation_deg=100.0, sodium_altitude_m=92000.0, asterism_rotation_deg=12.0
)


def test_preset_and_ref_loop_remove_the_science_path_ncpa(
    mini_cfg, ngs_loop_store, ngs_loop_products
):
    p = ngs_loop_products
    lut = build_lut(mini_cfg, p.m2c)
    mc = ngs_loop_store.read(p.keys["command_matrix"])  # the 60° node
    preset = make_preset(
        mini_cfg,
        lut,
        COND.elevation_deg,
        COND.derotation_deg,
        COND.sodium_altitude_m,
        COND.asterism_rotation_deg,
        command_matrix=mc,
    )
    res = ncpa_residuals(mini_cfg, p, preset, COND, zenith_angle_deg=90.0 - COND.elevation_deg)
    # measured: 54.0 nm uncorrected (49.0 nm RMS of LGS-path NCPA), 0.51 nm at preset
    # (0.9 %: interpolation, the runner's own SH model, the 60° Mc at 57°); 10.4 nm (19 %)
    # with the pupil-DM fit instead of Mc·s
    assert res["uncorrected"] > 40.0, res
    assert res["at_preset"] <= 0.2 * res["uncorrected"], res
    # the Ref loop (×50, 600 frames ≈ 3.6 τ) cleans up: measured 0.14 nm; without the Ref
    # offsets it drives the Ref WFS to flat and prints their differential NCPA: 7.4 nm
    assert res["after_ref"] < res["at_preset"], res
    assert res["after_ref_without_ref_offsets"] > 10 * res["after_ref"], res


def test_ref_gain_table_gain_keeps_tiqsa_out_of_the_offsets(mini_cfg, ngs_loop_products):
    p = ngs_loop_products
    full = (True,) * len(p.truth.sensors)
    r2 = reconstructor_noise_gain(p.truth.matrices[full], p.truth.observed[full])
    node = mini_cfg.ncpa.ref_gain.model_copy(
        update={"r_magnitudes": (16.8,), "frame_rates_hz": (mini_cfg.loops.ref.rate_hz,)}
    )  # NGS1 (REFWFS1, the fastest Ref sensor) at the Ref loop's rate
    cfg = mini_cfg.model_copy(update={"ncpa": mini_cfg.ncpa.model_copy(update={"ref_gain": node})})
    g = float(gain_table(cfg, r2).gain[0, 0])
    steps = 600
    offsets = {}
    for k in (1.0, 50.0):
        pm = PhysicalModel(
            mini_cfg, seed=0, options=RunnerOptions(duration_s=steps / 500, noise=False)
        )
        r = run_loop(pm, with_ref_gain(p, k * g), steps, truth_loop=True)
        assert not r.diverged
        offsets[k] = r.ngs["ref_offset_rms_m"] / 1e-9
    # measured over 1.2 s (600 frames, seed 0): 0.053 nm at the table's 3.7e-5, 2.53 nm at
    # 50× (over 2 s: 0.12 and 4.7 nm)
    assert offsets[50.0] > 10 * offsets[1.0], offsets
    assert offsets[50.0] > 1.0, offsets  # turbulence printed into the offsets, measurably
    assert offsets[1.0] < mini_cfg.ncpa.ref_gain.max_tiqsa_leak_nm, offsets
    assert np.isfinite(offsets[1.0])
