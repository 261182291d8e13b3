"""The shared symmetric stretch: eigenvalues 1 + m ± √(a₀² + a₄₅²) (closed form)."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.optics.affine import symmetric_stretch


@pytest.mark.parametrize("m, a0, a45", [(0.0, 0.0, 0.0), (0.02, -0.01, 0.005), (-0.1, 0.03, -0.04)])
def test_stretch_eigenvalues_and_axes(m, a0, a45):
    s = symmetric_stretch(m, a0, a45)
    np.testing.assert_array_equal(s, s.T)
    r = np.hypot(a0, a45)
    np.testing.assert_allclose(np.linalg.eigvalsh(s), [1 + m - r, 1 + m + r], atol=1e-15)
    # pure a₀ stretches x and squeezes y; pure a₄₅ does the same along the diagonals
    np.testing.assert_allclose(symmetric_stretch(0, a0, 0) @ [1, 0], [1 + a0, 0])
    d = np.array([1.0, 1.0]) / np.sqrt(2)
    np.testing.assert_allclose(symmetric_stretch(0, 0, a45) @ d, (1 + a45) * d)
