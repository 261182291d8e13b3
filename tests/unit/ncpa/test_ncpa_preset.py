"""The preset (ncpa/preset.py) on a synthetic LUT: interpolated LGS part, Ref offsets at
the rotated NGS positions, the amplitude limits (Zernike RMS and HO modal offsets)."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.ncpa.axes import LUTAxes
from morfeo_calib.ncpa.lut import NCPALut
from morfeo_calib.ncpa.model import basis_noll, ngs_field_positions, ref_coefficients
from morfeo_calib.ncpa.preset import PresetRefused, make_preset

NM = 1e-9


def _lut(cfg, scale_images=1.0):
    basis = basis_noll(cfg.ncpa)
    ax = LUTAxes(np.array([40.0, 60.0]), np.arange(4) * 90.0, np.array([85e3, 95e3]), 2.0, 1e3)
    table = np.zeros(ax.shape + (len(basis),))
    table[..., 0] = np.array([10.0, 30.0])[:, None, None] * NM  # Z5 linear in elevation
    images = scale_images * np.eye(20, len(basis))
    return NCPALut(ax, basis, table, images, {"W": np.ones((3, len(basis)))}, key="k")


def test_preset_interpolates_and_places_the_ref_offsets(mini_cfg):
    p = make_preset(mini_cfg, _lut(mini_cfg), 45.0, 10.0, 90e3, 30.0)
    c = p.datasets["lgs/coefficients"].data
    assert c[0] == pytest.approx(15 * NM) and np.all(c[1:] == 0)
    np.testing.assert_allclose(p.datasets["lgs/modal_offsets"].data, np.eye(20, c.size) @ c)
    np.testing.assert_allclose(p.datasets["lgs/slope_offsets/W"].data, np.full(3, 15 * NM))
    pos = ngs_field_positions(mini_cfg, ["NGS1"], 30.0)
    want = ref_coefficients(mini_cfg.ncpa, basis_noll(mini_cfg.ncpa), pos, 160.0)[0]
    np.testing.assert_allclose(p.datasets["ref/coefficients/REFWFS1"].data, want)
    other = make_preset(mini_cfg, _lut(mini_cfg), 45.0, 10.0, 90e3, 0.0)
    assert other.key != p.key
    assert not np.allclose(other.datasets["ref/coefficients/REFWFS1"].data, want, atol=0)
    assert p.metadata["modal_offsets_from"] == "pupil_dm_fit" and p.metadata["lut_key"] == "k"


def test_amplitude_limits(mini_cfg):
    low = mini_cfg.model_copy(
        update={"ncpa": mini_cfg.ncpa.model_copy(update={"max_preset_rms_nm": 20.0})}
    )
    make_preset(low, _lut(low), 45.0, 0.0, 90e3)  # 15 nm: accepted
    with pytest.raises(PresetRefused, match="LGS preset of 25.0 nm"):
        make_preset(low, _lut(low), 55.0, 0.0, 90e3)
    with pytest.raises(PresetRefused, match="LGS modal offsets of 45.0 nm"):
        make_preset(low, _lut(low, scale_images=3.0), 45.0, 0.0, 90e3)
