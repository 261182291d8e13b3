"""Π_misreg: physical commands Π c reproduce the ideal DM surface when the DM is
mis-registered as well as any command in the DM's modal space can (checked against a
direct least-squares fit on a finer, independent grid), and far better than applying
the ideal commands unchanged.

What is left after Π is the part of the shifted/rotated ideal surface outside the
physical modal space (mini's M4 controls 70 KL modes of 100 actuators), so the figure to
meet is that optimum, not a fixed fraction of the uncompensated error."""

from __future__ import annotations

import numpy as np

from morfeo_calib.modes.influence import influence_matrix
from morfeo_calib.modes.low_order import plane_grid_samples
from morfeo_calib.modes.planes import plane_models
from morfeo_calib.modes.stage import bases_from_product
from morfeo_calib.pipeline.build import plan, run_plan
from morfeo_calib.pipeline.executors import make_executor
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.schedule.conditions import dm_misregistration


def test_pi_compensates_a_known_misregistration(mini_cfg, tmp_path):
    dms = list(mini_cfg.dms)
    m4 = dms[0]
    mis = m4.misregistration.model_copy(
        update={"shift_x_m": 0.3 * m4.pitch_m, "rotation_deg": 1.0, "magnification": 0.01}
    )
    dms[0] = m4.model_copy(update={"misregistration": mis})
    cfg = mini_cfg.model_copy(update={"dms": tuple(dms)})
    store = Store(tmp_path)
    run_plan(
        cfg,
        plan(cfg, default_graph(), store, ["virtual_to_physical"]),
        store,
        make_executor(serial=True),
    )
    prod = store.read(store.entries("virtual_to_physical")[0].key)
    pi = prod.datasets["M4/Pi"].data
    assert not np.allclose(pi, np.eye(len(pi)))
    np.testing.assert_array_equal(
        prod.datasets["DM1/Pi"].data, np.eye(len(prod.datasets["DM1/Pi"].data))
    )

    bases = bases_from_product(store.read(store.entries("modal_basis")[0].key))
    pm = plane_models(cfg)["M4"]
    pts, w, _, _ = plane_grid_samples(pm.metapupil_m, pm.inner_diameter_m, 0.05)
    m2c = bases["M4"].m2c
    ideal = influence_matrix(pm.positions, pm.influence, pts) @ m2c
    seen = dm_misregistration(dms[0]).beam_to_dm()(pts)
    physical = influence_matrix(pm.positions, pm.influence, seen) @ m2c
    c = np.random.default_rng(2).standard_normal(m2c.shape[1]) / np.arange(1, m2c.shape[1] + 1)

    def err(cmd):
        r = physical @ cmd - ideal @ c
        return np.sqrt(w @ r**2 / (w @ (ideal @ c) ** 2))

    # the optimum in the physical modal space, by a second method on this grid
    sw = np.sqrt(w)
    best = np.linalg.lstsq(physical * sw[:, None], (ideal @ c) * sw, rcond=None)[0]
    assert err(pi @ c) <= 1.01 * err(best), (err(pi @ c), err(best))
    assert err(pi @ c) < 0.5 * err(c), (err(pi @ c), err(c))
