"""The assembled runner model on the mini configuration: shapes, states, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions


@pytest.fixture(scope="module")
def model(mini_cfg):
    return PhysicalModel(mini_cfg, seed=5, options=RunnerOptions(duration_s=0.05))


def test_dimensions_follow_the_configuration(mini_cfg, model):
    assert model.n_slopes == sum(derived.n_slopes(mini_cfg, w) for w in mini_cfg.wfs)
    assert model.n_commands == sum(
        len(derived.dm_actuator_positions(mini_cfg, d)) for d in mini_cfg.dms
    )
    assert [w.name for w in model.wfs] == [w.name for w in mini_cfg.wfs]
    assert list(model.slope_slices) == [w.name for w in mini_cfg.wfs]
    assert len(model.directions) == 25
    assert model.pixel_m == pytest.approx(0.05)
    assert len(model.screens) == len(mini_cfg.atmosphere.heights_m)
    out = model.step(0.01, np.zeros(model.n_commands))
    assert out.slopes.shape == (model.n_slopes,)
    assert out.science.wfe_m.shape == (25,)
    assert np.all((out.science.strehl > 0) & (out.science.strehl < 1))


def test_same_seed_same_run(mini_cfg, model):
    opts = RunnerOptions(duration_s=0.05)
    a = PhysicalModel(mini_cfg, seed=5, options=opts)
    b = PhysicalModel(mini_cfg, seed=5, options=opts)
    c = np.full(model.n_commands, 1e-8)
    np.testing.assert_array_equal(a.measure(0.02, c), b.measure(0.02, c))  # noise included
    np.testing.assert_array_equal(a.geometric_slopes(0.03), model.geometric_slopes(0.03))
    other = PhysicalModel(mini_cfg, seed=6, options=RunnerOptions(duration_s=0.0))
    assert not np.allclose(other.geometric_slopes(0.0), model.geometric_slopes(0.0))


def test_noise_free_read_returns_geometric_slopes(mini_cfg):
    m = PhysicalModel(mini_cfg, seed=1, options=RunnerOptions(noise=False, duration_s=0.0))
    geo = m.geometric_slopes(0.0)
    np.testing.assert_array_equal(m.read(geo), geo)
    assert np.abs(geo).max() > 0


def test_inhibition_and_sodium_focus_through_the_model(mini_cfg, model):
    geo = model.geometric_slopes(0.0)
    model.inhibit("LGSWFS3")
    try:
        s = model.read(geo)
        np.testing.assert_array_equal(s[model.slope_slices["LGSWFS3"]], 0.0)
        assert np.all(s[model.slope_slices["LGSWFS2"]] != 0.0)
    finally:
        model.inhibit("LGSWFS3", False)
    model.set_sodium_altitude_error({"LGSWFS1": 20.0})
    try:
        wfs = model.wfs_by_name("LGSWFS1")
        assert wfs.sodium_range_error_m == pytest.approx(20.0 * derived.airmass(mini_cfg))
        assert model.wfs_by_name("LGSWFS2").sodium_range_error_m == 0.0
    finally:
        model.set_sodium_altitude_error(0.0)
    assert all(w.sodium_range_error_m == 0.0 for w in model.wfs if w.kind == "lgs")


def test_zero_turbulence_and_commands_give_a_perfect_science_image(model):
    zero = [np.zeros(s.grid.size) for s in model.screens]
    res = model.science(0.0, None, zero)
    np.testing.assert_array_equal(res.wfe_m, 0.0)
    np.testing.assert_array_equal(res.strehl, 1.0)


def test_time_and_command_checks(model):
    with pytest.raises(ValueError, match="duration_s"):
        model.geometric_slopes(0.06)
    with pytest.raises(ValueError, match="actuator commands"):
        model.geometric_slopes(0.0, np.zeros(3))
    with pytest.raises(ValueError, match="unknown"):
        PhysicalModel(model.cfg, options=RunnerOptions(spot_fwhm_arcsec={"nope": 1.0}))


def test_precomputed_operators_match_the_phase_at_the_wfs_samples(mini_cfg):
    # The per-step path (slope operator ∘ interpolation, precomputed) against the slopes of
    # the OPD built on the fly at each WFS's samples — layers, and DMs with a true shift.
    from morfeo_calib.runner.propagation import Misregistration

    opts = RunnerOptions(
        noise=False,
        duration_s=0.01,
        dm_misregistration={"DM1": Misregistration(shift_x_m=0.3, rotation_rad=0.02)},
    )
    m = PhysicalModel(mini_cfg, seed=2, options=opts)
    c = np.random.default_rng(3).standard_normal(m.n_commands) * 1e-7
    t = 0.0073  # sub-pixel wind shifts on every layer
    s = m.geometric_slopes(t, c)
    for w in m.wfs:
        expect = w.sampling.slopes(m.wfs_opd(w.name, t, c))
        np.testing.assert_allclose(
            s[m.slope_slices[w.name]], expect, rtol=1e-9, atol=1e-9 * np.abs(expect).max()
        )
    # And the science path against the OPD of the science directions.
    r = m.science_opd(t, c)
    th = m.directions.theta
    pup = m.science_pupil
    for j in (0, 9, 24):
        direct = m.source_opd(pup.x, pup.y, th[j, 0], th[j, 1], np.inf, t, c)
        dm_part = direct - m.source_opd(pup.x, pup.y, th[j, 0], th[j, 1], np.inf, t)
        # Layers: identical weights; DMs: the DM-frame grid's bilinear error (≲ 6e-4).
        np.testing.assert_allclose(r[j], direct, atol=1e-3 * np.abs(dm_part).max())


def test_dm_to_slopes_built_by_sample_blocks_is_the_same(mini_cfg, model, monkeypatch):
    import morfeo_calib.runner.physical_model as pmod

    monkeypatch.setattr(pmod, "INFLUENCE_BLOCK_BYTES", 8 * 100 * 37)  # ~37 samples a block
    blocked = PhysicalModel(mini_cfg, seed=5, options=RunnerOptions(duration_s=0.05))
    np.testing.assert_allclose(blocked.dm_to_slopes, model.dm_to_slopes, rtol=0, atol=1e-9)


def test_a_calibration_model_has_the_loop_models_sensors_and_dms(mini_cfg, model):
    cal = PhysicalModel(mini_cfg, seed=5, options=RunnerOptions(atmosphere=False))
    assert cal.screens == [] and cal.layers == []
    assert cal._dm_to_slopes is None  # the dense interaction only when read
    for w, d in (("LGSWFS2", "M4"), ("LGSWFS5", "DM1"), ("LOWFS3", "DM2")):
        want = model.dm_to_slopes[model.slope_slices[w]][:, model.command_slices[d]]
        np.testing.assert_array_equal(cal.dm_block(w, d), want)
    np.testing.assert_array_equal(cal.dm_to_slopes, model.dm_to_slopes)


def _with_budget(cfg, gib: float):
    return cfg.model_copy(
        update={"compute": cfg.compute.model_copy(update={"memory_limit_gib": gib})}
    )


def test_a_model_over_the_memory_budget_is_refused_before_its_operators(mini_cfg, monkeypatch):
    """The layer operators (sized from the first layer, the science interpolation at its
    four-weight bound), the screens and the dense DM interaction are checked against the
    budget before they are built: a clear error naming validation.oversampling, not the
    operating system killing the gate."""
    from morfeo_calib.errors import MorfeoError
    from morfeo_calib.runner import physical_model as pm

    seen: dict = {}
    spy = pm.check_model_memory

    def record(cfg, oversampling, parts):
        seen.update(parts)
        spy(cfg, oversampling, parts)

    monkeypatch.setattr(pm, "check_model_memory", record)
    ok = PhysicalModel(mini_cfg, options=RunnerOptions(duration_s=0.05, oversampling=2))
    built = sum(
        pm.csr_bytes(a) + pm.csr_bytes(b)
        for a, b in zip(ok._layer_to_slopes[1:], ok._layer_to_science[1:], strict=True)
    )
    layer_key = next(k for k in seen if "layer operators" in k)
    assert built <= seen[layer_key] <= 1.5 * built  # a bound, and a close one
    assert seen["the DM interaction"] == ok.dm_to_slopes.nbytes
    need_gib = sum(seen.values()) / 2**30
    # a budget below the whole model (the screens' own check, which comes first, set aside)
    monkeypatch.setattr(pm, "check_screen_memory", lambda *a, **k: None)
    with pytest.raises(MorfeoError, match=r"validation\.oversampling") as err:
        PhysicalModel(
            _with_budget(mini_cfg, 0.5 * need_gib),
            options=RunnerOptions(duration_s=0.05, oversampling=2),
        )
    assert "layer operators" in str(err.value) and "oversampling 2" in str(err.value)
    PhysicalModel(  # the same model within a budget that holds it
        _with_budget(mini_cfg, 2 * need_gib), options=RunnerOptions(duration_s=0.05, oversampling=2)
    )
