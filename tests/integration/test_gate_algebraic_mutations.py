"""The gate's mutation suite (issue 18): every product type of the gate's set mutated in
the ways an independent campaign found the closed loop alone let through — each must be
rejected by a *named* algebraic check before any loop runs, and the correct products
must pass every one of them.

The mutations act on the product set as the gate loads it from the store
(:func:`~morfeo_calib.runner.algebraic_checks.load_product_set`), one runner model for
all; tests/integration/test_gate_mutations.py writes mutated products into a store and
goes through :func:`~morfeo_calib.runner.gate.validate` and the CLI.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from morfeo_calib.runner.algebraic_checks import algebraic_checks, load_product_set
from morfeo_calib.runner.gate import runner_options
from morfeo_calib.runner.loop import load_products
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

ELEV = 60.0


@pytest.fixture(scope="module")
def setup(mini_cfg, gate_store):
    products = load_products(mini_cfg, gate_store, ELEV)
    ps = load_product_set(mini_cfg, gate_store, ELEV, products)
    opt = runner_options(mini_cfg, RunnerOptions(duration_s=0.05, subharmonic_levels=0))
    pm = PhysicalModel(mini_cfg, zenith_angle_deg=90.0 - ELEV, seed=0, options=opt)
    return ps, pm


def _lgs_blocks(pm):
    return [
        (pm.slope_slices[s.name].start, pm.slope_slices[s.name].stop)
        for s in pm.wfs
        if s.kind == "lgs"
    ]


def _filter(ps, loop, **changes):
    return {**ps.filters, loop: dataclasses.replace(ps.filters[loop], **changes)}


def _scaled(ps, loop, factor):
    return _filter(ps, loop, num=ps.filters[loop].num * factor)


def _swap_rows(m, i, j):
    m = m.copy()
    m[[i, j]] = m[[j, i]]
    return m


def _swap_xy(mc, blocks):
    out = mc.copy()
    for a, b in blocks:
        h = (b - a) // 2
        out[:, a:b] = np.concatenate([mc[:, a + h : b], mc[:, a : h + a]], axis=1)
    return out


def _swap_lgs(mc, blocks):
    (a0, a1), (b0, b1) = blocks[0], blocks[2]
    out = mc.copy()
    out[:, a0:a1], out[:, b0:b1] = mc[:, b0:b1], mc[:, a0:a1]
    return out


P100, P010, P001, P110, P111 = (
    (True, False, False),
    (False, True, False),
    (False, False, True),
    (True, True, False),
    (True, True, True),
)


def _swap_patterns(mats, a, b):
    return {**mats, a: mats[b], b: mats[a]}


def _rotated_pi(ps, cfg):
    n = [d.n_modes for d in cfg.dms]
    pi = np.eye(sum(n))
    pi[[0, 1]] = pi[[1, 0]]  # M4 tip <-> tilt in Π, the stored Mc kept
    return pi


def _ttf_in_a_rotated_frame(ps, cfg):
    """Mc and H rebuilt *consistently* (Π P R F, H = I − Mc D_DM) with an F_TTF whose
    LGSWFS1 block is made from its subaperture centroids in a lenslet frame rotated by
    90° ((x, y) → (−y, x): its "focus" signature is then a curl), the stored centroids
    changed alike: the factor and POLC checks are satisfied, the runner's own LGSWFS1
    focus signature is not filtered."""
    from morfeo_calib.runner.algebraic_checks import ttf_basis

    lgs = [w.name for w in cfg.wfs if w.kind == "lgs"]
    c = ps.lgs_centroids[lgs[0]]
    cents = {**ps.lgs_centroids, lgs[0]: np.column_stack([-c[:, 1], c[:, 0]])}
    u = ttf_basis([cents[w] for w in lgs])
    pp = ps.p if ps.pi is None else ps.pi @ ps.p
    pr = pp @ ps.r
    mc = pr - (pr @ u) @ u.T
    return {"mc": mc, "lgs_centroids": cents, "h": np.eye(len(ps.h)) - mc @ ps.d_dm}


def _consistent_scaled_mc(ps, factor):
    """Mc and H scaled consistently (H = I − Mc D_DM), the factors left as stored."""
    mc = factor * ps.mc
    return {"mc": mc, "h": np.eye(len(ps.h)) - mc @ ps.d_dm}


def _wrong_combiner(ps):
    c = dict(ps.lo_combiner)
    c["M4"] = c["M4"][:, [1, 0, 2, 3, 4, 5, 6]]
    return c


# (id, mutation(ps, pm, cfg) -> replacements, checks of which at least one must fail)
MUTATIONS = [
    # command_matrix
    ("mc_sign_flipped", lambda ps, pm, cfg: {"mc": -ps.mc}, ["mc_factors"]),
    ("mc_x_y_swapped", lambda ps, pm, cfg: {"mc": _swap_xy(ps.mc, _lgs_blocks(pm))},
     ["mc_factors"]),
    ("mc_two_lgs_swapped", lambda ps, pm, cfg: {"mc": _swap_lgs(ps.mc, _lgs_blocks(pm))},
     ["mc_factors"]),
    ("mc_without_f_ttf", lambda ps, pm, cfg: {"mc": ps.p @ ps.r},
     ["mc_factors", "mc_ttf_blind_LGSWFS1", "polc_h_consistent"]),
    ("mc_scaled_1_1", lambda ps, pm, cfg: {"mc": 1.1 * ps.mc}, ["mc_factors"]),
    ("mc_one_percent_noise", lambda ps, pm, cfg: {
        "mc": ps.mc + 0.01 * np.std(ps.mc) * np.random.default_rng(1).standard_normal(ps.mc.shape)
    }, ["mc_factors"]),
    ("mc_rows_of_dm1_zeroed", lambda ps, pm, cfg: {"mc": np.vstack([ps.mc[:110], 0 * ps.mc[110:]])},
     ["mc_factors"]),
    # polc
    ("h_without_f_ttf", lambda ps, pm, cfg: {"h": np.eye(len(ps.h)) - ps.p @ ps.r @ ps.d_dm},
     ["polc_h_consistent"]),
    ("h_identity", lambda ps, pm, cfg: {"h": np.eye(len(ps.h))}, ["polc_h_consistent"]),
    ("h_sign_flipped", lambda ps, pm, cfg: {"h": -ps.h}, ["polc_h_consistent"]),
    ("d_dm_scaled_1_2", lambda ps, pm, cfg: {"d_dm": 1.2 * ps.d_dm},
     ["dm_interaction_M4", "polc_h_consistent"]),
    ("d_dm_dm2_zeroed", lambda ps, pm, cfg: {
        "d_dm": np.hstack([ps.d_dm[:, :70], 0 * ps.d_dm[:, 70:110], ps.d_dm[:, 110:]])
    }, ["dm_interaction_DM2"]),
    # reconstructor, projection, virtual_to_physical, layer_interaction
    ("r_scaled_0_9", lambda ps, pm, cfg: {"r": 0.9 * ps.r}, ["mc_factors"]),
    ("p_dm_rows_swapped", lambda ps, pm, cfg: {"p": _swap_rows(ps.p, 72, 112)}, ["mc_factors"]),
    ("pi_not_applied_to_mc", lambda ps, pm, cfg: {"pi": _rotated_pi(ps, cfg)}, ["mc_factors"]),
    # (a shift or a scaling of the centroids leaves the TT/focus span unchanged: x and y
    # exchanged does not)
    ("centroids_x_y_swapped", lambda ps, pm, cfg: {
        "lgs_centroids": {k: v[:, ::-1] for k, v in ps.lgs_centroids.items()}
    }, ["mc_factors"]),
    # modal_basis
    ("m2c_m4_tip_tilt_swapped", lambda ps, pm, cfg: {
        "m2c": {**ps.m2c, "M4": ps.m2c["M4"][:, [1, 0, *range(2, 70)]]}
    }, ["dm_interaction_modes_M4"]),
    ("m2c_dm1_scaled_1_1", lambda ps, pm, cfg: {"m2c": {**ps.m2c, "DM1": 1.1 * ps.m2c["DM1"]}},
     ["dm_interaction_DM1"]),
    # temporal_filters: plant claims, controllers, ramps
    ("ho_gain_0_9_claiming_delay_1", lambda ps, pm, cfg: {
        "filters": _filter(ps, "ho", num=np.array([0.9]), delay_frames=1.0)
    }, ["temporal_filters_ho_delay", "temporal_filters_ho_response",
        "temporal_filters_ho_stability"]),
    ("ho_claims_1000_hz", lambda ps, pm, cfg: {"filters": _filter(ps, "ho", rate_hz=1000.0)},
     ["temporal_filters_ho_rate"]),
    ("ho_gain_ten_times_too_low", lambda ps, pm, cfg: {"filters": _scaled(ps, "ho", 0.1)},
     ["temporal_filters_ho_response"]),
    ("ho_gain_three_times", lambda ps, pm, cfg: {"filters": _scaled(ps, "ho", 3.0)},
     ["temporal_filters_ho_response", "temporal_filters_ho_stability"]),
    ("ho_leaky", lambda ps, pm, cfg: {"filters": _filter(ps, "ho", den=np.array([1.0, -0.9]))},
     ["temporal_filters_ho_response"]),
    ("ho_ramp_tripled", lambda ps, pm, cfg: {
        "filters": _filter(ps, "ho", gain_ramp=3 * ps.filters["ho"].gain_ramp)
    }, ["temporal_filters_ho_ramp"]),
    ("lo_tip_tilt_gain_x3", lambda ps, pm, cfg: {"filters": _scaled(ps, "lo_tip_tilt", 3.0)},
     ["temporal_filters_lo_tip_tilt_response"]),
    ("lo_tip_tilt_gain_x0_1", lambda ps, pm, cfg: {"filters": _scaled(ps, "lo_tip_tilt", 0.1)},
     ["temporal_filters_lo_tip_tilt_response"]),
    ("lo_tip_tilt_claims_delay_0", lambda ps, pm, cfg: {
        "filters": _filter(ps, "lo_tip_tilt", delay_frames=0.0)
    }, ["temporal_filters_lo_tip_tilt_delay"]),
    ("lo_focus_gain_x2", lambda ps, pm, cfg: {"filters": _scaled(ps, "lo_focus", 2.0)},
     ["temporal_filters_lo_focus_response"]),
    ("ref_sign_flipped", lambda ps, pm, cfg: {"filters": _scaled(ps, "ref", -1.0)},
     ["temporal_filters_ref_response", "temporal_filters_ref_stability"]),
    ("ref_gain_x10", lambda ps, pm, cfg: {"filters": _scaled(ps, "ref", 10.0)},
     ["temporal_filters_ref_response"]),
    ("ref_claims_500_hz", lambda ps, pm, cfg: {"filters": _filter(ps, "ref", rate_hz=500.0)},
     ["temporal_filters_ref_rate"]),
    # lo_reconstructor and the LO patterns of multirate_lut
    ("lo_tip_tilt_swapped", lambda ps, pm, cfg: {
        "lo_matrices": {**ps.lo_matrices, P111: _swap_rows(ps.lo_matrices[P111], 0, 1)}
    }, ["lo_lut_111"]),
    ("lo_patterns_100_010_swapped", lambda ps, pm, cfg: {
        "lo_matrices": _swap_patterns(ps.lo_matrices, P100, P010)
    }, ["lo_lut_100", "lo_lut_010"]),
    ("lo_patterns_110_111_swapped", lambda ps, pm, cfg: {
        "lo_matrices": _swap_patterns(ps.lo_matrices, P110, P111)
    }, ["lo_lut_110", "lo_lut_111"]),
    ("lo_reconstructor_x3", lambda ps, pm, cfg: {
        "lo_matrices": {**ps.lo_matrices, P111: 3 * ps.lo_matrices[P111]}
    }, ["lo_lut_111"]),
    ("lo_pattern_001_sign", lambda ps, pm, cfg: {
        "lo_matrices": {**ps.lo_matrices, P001: -ps.lo_matrices[P001]}
    }, ["lo_lut_001"]),
    ("lo_combiner_tip_tilt_swapped", lambda ps, pm, cfg: {"lo_combiner": _wrong_combiner(ps)},
     ["lo_lut_111"]),
    # ref_reconstructor and the Ref patterns of multirate_lut
    ("ref_loop_sign_flipped", lambda ps, pm, cfg: {
        "ref_matrices": {p: -m for p, m in ps.ref_matrices.items()}
    }, ["ref_lut_111_sign", "ref_lut_100_sign"]),
    ("ref_patterns_100_001_swapped", lambda ps, pm, cfg: {
        "ref_matrices": _swap_patterns(ps.ref_matrices, P100, P001)
    }, ["ref_lut_100_gain", "ref_lut_001_gain"]),
    ("ref_reconstructor_x3", lambda ps, pm, cfg: {
        "ref_matrices": {**ps.ref_matrices, P111: 3 * ps.ref_matrices[P111]}
    }, ["ref_lut_111_gain"]),
    ("ref_pattern_110_x0_1", lambda ps, pm, cfg: {
        "ref_matrices": {**ps.ref_matrices, P110: 0.1 * ps.ref_matrices[P110]}
    }, ["ref_lut_110_gain"]),
    # mutations of our own (issue 18, second round: not in the campaign's list)
    ("ttf_filter_in_a_rotated_lenslet_frame", lambda ps, pm, cfg: _ttf_in_a_rotated_frame(
        ps, cfg), ["mc_ttf_blind_LGSWFS1"]),
    ("mc_and_h_scaled_consistently", lambda ps, pm, cfg: _consistent_scaled_mc(ps, 1.15),
     ["mc_factors"]),
    ("ref_patterns_010_011_swapped", lambda ps, pm, cfg: {
        "ref_matrices": _swap_patterns(ps.ref_matrices, P010, (False, True, True))
    }, ["ref_lut_010_gain", "ref_lut_011_gain", "ref_lut_010_sign", "ref_lut_011_sign"]),
    ("ref_to_dm_sign_flipped", lambda ps, pm, cfg: {"ref_to_dm": -ps.ref_to_dm},
     ["ref_lut_111_sign"]),
    ("lo_pattern_101_x0_3", lambda ps, pm, cfg: {
        "lo_matrices": {**ps.lo_matrices, (True, False, True): 0.3 * ps.lo_matrices[
            (True, False, True)]}
    }, ["lo_lut_101"]),
    ("ref_claims_delay_0", lambda ps, pm, cfg: {"filters": _filter(ps, "ref", delay_frames=0.0)},
     ["temporal_filters_ref_delay"]),
]  # fmt: skip


def test_the_suite_covers_every_product_type_with_30_mutations():
    assert len(MUTATIONS) >= 30
    assert len({m[0] for m in MUTATIONS}) == len(MUTATIONS)


def test_correct_products_pass_every_algebraic_check(mini_cfg, setup):
    ps, pm = setup
    checks = algebraic_checks(mini_cfg, pm, ps)
    assert all(c.passed for c in checks), "\n".join(c.describe() for c in checks if not c.passed)
    names = {c.name for c in checks}
    assert {"mc_factors", "polc_h_consistent", "lo_lut_111", "ref_lut_111_sign"} <= names
    assert sum(n.startswith("lo_lut_") for n in names) == 7  # every LO pattern
    assert sum(n.startswith("ref_lut_") for n in names) == 14  # every Ref pattern, 2 each
    # margins: every check but the closed-loop spectral radii (a slow loop's radius is
    # 1 − g: 0.9994 for the Ref integrator) at least 30 % inside its threshold
    margins = {c.name: c.relative_margin for c in checks if not c.name.endswith("_stability")}
    assert min(margins.values()) > 0.3, sorted(margins.items(), key=lambda x: x[1])[:3]


@pytest.mark.parametrize("name,mutate,expected", MUTATIONS, ids=[m[0] for m in MUTATIONS])
def test_mutation_is_rejected_by_a_named_check(mini_cfg, setup, name, mutate, expected):
    ps, pm = setup
    bad = dataclasses.replace(ps, **mutate(ps, pm, mini_cfg))
    checks = algebraic_checks(mini_cfg, pm, bad)
    failed = {c.name for c in checks if not c.passed}
    assert failed, f"{name} passed every algebraic check"
    assert failed & set(expected), (name, sorted(failed))
