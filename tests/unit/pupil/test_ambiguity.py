"""Issue 30: a flux map that an error would leave unchanged cannot verify its estimate.

The maps are the pupil model's own (exact annulus-with-vanes fractions) with photon and
read noise. mini's six vanes make the pupil symmetric under a 180° rotation, so a shift
``δ`` read from a map written upside down is ``−δ`` with the same χ²; LGSWFS1 and LGSWFS4
have the same lenslets (10 × 10, 6.2°), so either's map fits the other exactly as well.
A magnification is unchanged by the rotation, and another WFS's lenslets (8° apart) put
the vanes elsewhere: that map is verified when its lenslets are unique.
"""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.config import derived
from morfeo_calib.products.store import Store
from morfeo_calib.pupil.apply import effective_config
from morfeo_calib.pupil.fit import FluxMap, model_flux
from morfeo_calib.pupil.product import estimate_all, to_product
from morfeo_calib.sensors.lenslets import PupilImage

pytestmark = pytest.mark.slow  # several pupil fits per map (~1 s each)


def _map(cfg, name, image, seed=0, scale=2000.0):
    w = next(x for x in cfg.wfs if x.name == name)
    f = model_flux(derived.lenslet_grid(cfg, w), derived.pupil(cfg), image, scale)
    s = np.sqrt(f + 49.0)
    return FluxMap(name, f + s * np.random.default_rng(seed).standard_normal(f.shape), s)


@pytest.fixture(scope="module")
def unique(mini_cfg):
    """mini with LGSWFS4's lenslets turned to 30°: LGSWFS1's are then its own."""
    wfs = tuple(
        w.model_copy(update={"lenslet_rotation_deg": 30.0}) if w.name == "LGSWFS4" else w
        for w in mini_cfg.wfs
    )
    return mini_cfg.model_copy(update={"wfs": wfs})


def test_a_shifted_map_is_unverified_its_180_degree_turn_fits_as_well(unique):
    (v,) = estimate_all(unique, [_map(unique, "LGSWFS1", PupilImage(0.3, -0.1))])
    assert v.valid and v.unverified is not None
    assert "rotated by 180°" in v.unverified and "same lenslets" not in v.unverified


def test_a_magnified_map_on_unique_lenslets_is_verified(unique):
    (v,) = estimate_all(unique, [_map(unique, "LGSWFS1", PupilImage(0.0, 0.0, 0.01))])
    assert v.valid and v.unverified is None, v.unverified


def test_a_map_that_fits_another_wfs_equally_is_unverified(mini_cfg):
    (v,) = estimate_all(mini_cfg, [_map(mini_cfg, "LGSWFS1", PupilImage(0.0, 0.0, 0.01))])
    assert v.valid and "LGSWFS4 (same lenslets)" in v.unverified
    assert "LGSWFS2" not in v.unverified  # 8° apart: the vanes tell them apart


def test_build_keeps_the_newest_valid_estimate_per_wfs(unique, tmp_path):
    """LGSWFS1 estimated, then LGSWFS3 alone: both stay applied (accepted), each from its
    product; a newer LGSWFS1 estimate supersedes the older one and says so."""
    store = Store(tmp_path / "s")
    maps1 = [_map(unique, "LGSWFS1", PupilImage(0.0, 0.0, 0.01), seed=1)]
    first = to_product(unique, estimate_all(unique, maps1), maps1, source="a")
    maps3 = [_map(unique, "LGSWFS3", PupilImage(0.0, 0.0, -0.012), seed=2)]
    second = to_product(unique, estimate_all(unique, maps3), maps3, source="b")
    store.write(first)
    store.write(second)
    cfg, notes = effective_config(unique, store, accept_unverified=True)
    by = {n.wfs: n for n in notes}
    assert by["LGSWFS1"].applied and by["LGSWFS1"].key == first.key
    assert by["LGSWFS3"].applied and by["LGSWFS3"].key == second.key
    reg = {w.name: w.pupil_registration for w in cfg.wfs}
    assert reg["LGSWFS1"].magnification == pytest.approx(0.01, abs=1e-3)
    assert reg["LGSWFS3"].magnification == pytest.approx(-0.012, abs=1e-3)
    # without accepting: LGSWFS1 (unique lenslets, no shift) is verified, LGSWFS3 is not
    cfg, notes = effective_config(unique, store)
    by = {n.wfs: n for n in notes}
    assert by["LGSWFS1"].applied and not by["LGSWFS3"].applied
    assert "unverified" in by["LGSWFS3"].describe()
    maps1b = [_map(unique, "LGSWFS1", PupilImage(0.0, 0.0, 0.02), seed=3)]
    third = to_product(unique, estimate_all(unique, maps1b), maps1b, source="c")
    store.write(third)
    _, notes = effective_config(unique, store)
    by = {n.wfs: n for n in notes}
    assert by["LGSWFS1"].key == third.key and by["LGSWFS1"].superseded == (first.key,)
    assert "supersedes" in by["LGSWFS1"].describe()
