"""The memoised LO → DM combiner equals the direct computation, whatever the field
rotation (it depends on the telescope and DMs only), and hands out copies."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.schedule import ngs_cache
from morfeo_calib.schedule.conditions import ngs_frame
from morfeo_calib.tomography.low_order import lo_to_dm_commands


def test_combiner_is_independent_of_the_field_rotation_and_memoised(mini_cfg):
    direct = lo_to_dm_commands(mini_cfg)
    turned = lo_to_dm_commands(ngs_frame(mini_cfg, {"field_rotation_deg": 17.0}))
    for name, c in direct.items():
        np.testing.assert_array_equal(c, turned[name])
    a = ngs_cache.lo_combiner(mini_cfg)
    b = ngs_cache.lo_combiner(ngs_frame(mini_cfg, {"field_rotation_deg": 3.0}))
    for name, c in direct.items():
        np.testing.assert_array_equal(a[name], c)
        np.testing.assert_array_equal(b[name], c)
    a["M4"][:] = 0.0  # a caller's copy: the cache is untouched
    np.testing.assert_array_equal(ngs_cache.lo_combiner(mini_cfg)["M4"], direct["M4"])
    dms = list(mini_cfg.dms)
    dms[0] = dms[0].model_copy(update={"pitch_m": 0.7})
    other = mini_cfg.model_copy(update={"dms": tuple(dms)})
    assert ngs_cache._key(other) != ngs_cache._key(mini_cfg)


# ------------------------------------------------------------ the LO geometry of a node


def _direct_lut(cfg, rho: float, validity):
    """The LO multirate pattern as the stage computed it before the memo: everything
    from the turned configuration, per pattern."""
    from morfeo_calib.multirate.lut import fast_pattern
    from morfeo_calib.tomography.low_order import lo_dc_weights, lo_reconstructor, lo_sensors

    turned = ngs_frame(cfg, {"field_rotation_deg": rho})
    eff = fast_pattern(validity, [w.frame_rate_hz for w in lo_sensors(turned)])
    r, observed = lo_reconstructor(turned, eff)
    return r, observed, eff, lo_dc_weights(turned, validity)


@pytest.mark.parametrize("rho", [0.0, 1.145, -17.3, 61.0])
def test_lo_node_geometry_is_the_direct_computation(mini_cfg, morfeo_cfg, rho):
    from morfeo_calib.multirate.lut import all_patterns
    from morfeo_calib.sensors.noise import wfs_slope_noise
    from morfeo_calib.tomography.low_order import (
        lo_dc_weights,
        lo_interaction,
        lo_reconstructor,
        lo_sensors,
        lo_tip_tilt_variances,
        lo_weights,
    )

    for cfg in (mini_cfg, morfeo_cfg):
        turned = ngs_frame(cfg, {"field_rotation_deg": rho})
        g = ngs_cache.lo_node_geometry(cfg, rho)
        d, slices = lo_interaction(turned)
        np.testing.assert_array_equal(g.d, d)
        assert list(g.slices) == slices
        np.testing.assert_array_equal(g.weights, lo_weights(turned))
        np.testing.assert_array_equal(g.tt_variances, lo_tip_tilt_variances(turned))
        # and from each sensor's slope noise, as the weights were formed before the memo
        noises = [wfs_slope_noise(turned, w) for w in lo_sensors(turned)]
        w = np.concatenate([a for sn in noises for a in (1.0 / sn.xx, 1.0 / sn.yy)])
        np.testing.assert_array_equal(g.weights, w)
        tt = [0.5 * (1.0 / np.sum(1.0 / sn.xx) + 1.0 / np.sum(1.0 / sn.yy)) for sn in noises]
        np.testing.assert_array_equal(g.tt_variances, np.array(tt))
        for p in all_patterns(len(slices)):
            r, obs = lo_reconstructor(turned, p)
            rg, obsg = g.reconstructor(p)
            np.testing.assert_array_equal(rg, r)
            assert obsg == obs
            np.testing.assert_array_equal(g.dc_weights(p), lo_dc_weights(turned, p))
        assert not g.d.flags.writeable and not g.weights.flags.writeable


@pytest.mark.parametrize("rho", [0.0, 2.5])
def test_lo_stages_equal_the_direct_rebuild(mini_cfg, rho):
    """The ``multirate_lut`` (LO) and ``lo_reconstructor`` products of a node, through
    the stages' compute on the restricted view, bit for bit those of the direct path."""
    from morfeo_calib.multirate import stage as mst
    from morfeo_calib.pipeline.stage import StageContext
    from morfeo_calib.pipeline.view import restricted
    from morfeo_calib.tomography.low_order import lo_dc_weights, lo_interaction, lo_reconstructor
    from morfeo_calib.tomography.ngs_stage import LO_STAGE

    serial = lambda fn, xs: [fn(x) for x in xs]  # noqa: E731
    ngs_cache._geometry.clear()
    view = restricted(mini_cfg, mst.STAGE.reads, "multirate_lut")
    variants = [v for v in mst._variants(mini_cfg) if v["loop"] == "lo"]
    assert len(variants) == 7
    for v in variants:
        res = mst.STAGE.compute(StageContext(view, {"field_rotation_deg": rho, **v}, {}, serial))
        r, observed, eff, dc = _direct_lut(mini_cfg, rho, tuple(v["validity"]))
        np.testing.assert_array_equal(res.datasets["R"].data, r)
        np.testing.assert_array_equal(res.datasets["observed"].data, observed)
        np.testing.assert_array_equal(res.datasets["effective_validity"].data, eff)
        np.testing.assert_array_equal(res.datasets["dc_weights"].data, dc)
    view = restricted(mini_cfg, LO_STAGE.reads, "lo_reconstructor")
    res = LO_STAGE.compute(StageContext(view, {"field_rotation_deg": rho}, {}, serial))
    turned = ngs_frame(mini_cfg, {"field_rotation_deg": rho})
    r, observed = lo_reconstructor(turned)
    np.testing.assert_array_equal(res.datasets["R"].data, r)
    np.testing.assert_array_equal(res.datasets["D"].data, lo_interaction(turned)[0])
    np.testing.assert_array_equal(res.datasets["observed"].data, observed)
    np.testing.assert_array_equal(
        res.datasets["dc_weights"].data, lo_dc_weights(turned, (True,) * 3)
    )
    assert res.datasets["D"].data.flags.writeable  # the product's copy, not the memo's
    assert len(ngs_cache._geometry) == 1  # one geometry for the node's 8 products


def test_lo_node_geometry_key_follows_what_it_reads(mini_cfg):
    base = ngs_cache._geometry_key(mini_cfg, 1.0)
    assert ngs_cache._geometry_key(mini_cfg, 1.0 + 1e-12) != base
    ngs = list(mini_cfg.ngs)
    ngs[0] = ngs[0].model_copy(update={"magnitudes": {"H": 14.0, "R": 16.8}})
    assert ngs_cache._geometry_key(mini_cfg.model_copy(update={"ngs": tuple(ngs)}), 1.0) != base
    wfs = [w.model_copy(update={"frame_rate_hz": 300.0}) if w.name == "LOWFS3" else w
           for w in mini_cfg.wfs]  # fmt: skip
    assert ngs_cache._geometry_key(mini_cfg.model_copy(update={"wfs": tuple(wfs)}), 1.0) != base
    tel = mini_cfg.telescope.model_copy(update={"spider_width_m": 0.2})
    assert ngs_cache._geometry_key(mini_cfg.model_copy(update={"telescope": tel}), 1.0) != base
