"""The runner's DM interaction converges at first order in its pixel, and the gate's
extrapolation to zero pixel size (``runner_dm_mode_response``: ``2 T(h/2) − T(h)``)
removes that order — checked on the runner alone, against its own finer samplings.

The runner's response of M4 (the DM with the finest pitch, where the sampling error is
largest) is measured at oversampling 1, 2, 4 and 8 on sensors-and-DMs-only models. The
plain error against the oversampling-8 extrapolation halves with each doubling (first
order); the extrapolation from (1, 2) and from (2, 4) is more than 3 times closer to it
than the plain response of the coarser sampling of the pair, and closer than that of the
finer one (measured: 0.055 / 0.027 / 0.014 plain at 1 / 2 / 4; 0.012 and 0.0049
extrapolated).
"""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions


@pytest.fixture(scope="module")
def responses(mini_cfg):
    lgs = [w.name for w in mini_cfg.wfs if w.kind == "lgs"][:2]
    out = {}
    for ov in (1, 2, 4, 8):
        pm = PhysicalModel(mini_cfg, options=RunnerOptions(oversampling=ov, atmosphere=False))
        out[ov] = np.vstack([pm.dm_block(w, "M4") for w in lgs])
    return out


def _err(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_the_sampling_error_is_first_order_and_the_extrapolation_removes_it(responses):
    t = responses
    best = 2.0 * t[8] - t[4]
    plain = [_err(t[ov], best) for ov in (1, 2, 4)]
    assert plain[1] / plain[0] == pytest.approx(0.5, abs=0.07), plain
    assert plain[2] / plain[1] == pytest.approx(0.5, abs=0.07), plain
    for i, ov in enumerate((1, 2)):
        extrapolated = _err(2.0 * t[2 * ov] - t[ov], best)
        assert extrapolated < 0.3 * plain[i], (ov, extrapolated, plain)
        assert extrapolated < 0.6 * plain[i + 1], (ov, extrapolated, plain)
