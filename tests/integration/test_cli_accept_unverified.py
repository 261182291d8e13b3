"""Issue 30: ``build`` applies an unverified estimate only with ``--accept-unverified``,
and says per DM which product each placement came from (``--dry-run``: nothing built)."""

from __future__ import annotations

import numpy as np

from morfeo_calib.config import load_config
from morfeo_calib.misregistration.measurement import MeasuredInteraction
from morfeo_calib.misregistration.product import EstimationOutcome, to_product
from morfeo_calib.optics.misregistration import Misregistration
from morfeo_calib.products.store import Store
from tests.conftest import MINI
from tests.integration.test_cli_edges import invoke


def _write(store, dms, unverified, salt):
    cfg = load_config(MINI)
    outcome = EstimationOutcome(
        pairs=(), combined=None, dm_estimates=dms, valid=True, reasons=(),
        zenith_angle_deg=30.0, dm_std_pitch={d: 0.01 for d in dms}, unverified=unverified,
    )  # fmt: skip
    meas = [MeasuredInteraction("LGSWFS1", "M4", (5, 6), np.full((4, 2), salt), 30.0)]
    p = to_product(cfg, outcome, meas, source="test")
    store.write(p)
    return p.key


def test_build_names_the_product_of_each_placement_and_waits_for_acceptance(tmp_path):
    store = Store(tmp_path / "s")
    m4 = _write(store, {"M4": Misregistration(shift_x_m=0.4)}, {}, 1.0)
    dm2 = _write(store, {"DM2": Misregistration(shift_y_m=0.5)},
                 {"DM2": "DM2 is seen by 1 measurement pair"}, 2.0)  # fmt: skip
    args = ["build", "--dry-run", "--config", str(MINI), "--store", str(tmp_path / "s")]
    r = invoke(*args)
    assert r.returncode == 0, r.stdout + r.stderr
    out = " ".join(r.stdout.split())
    assert f"M4: estimate {m4[:24]}" in out and "(applied)" in out
    assert f"DM2: estimate {dm2[:24]} not applied: unverified" in out
    assert "--accept-unverified" in out
    r = invoke(*args, "--accept-unverified")
    assert r.returncode == 0, r.stdout + r.stderr
    out = " ".join(r.stdout.split())
    assert f"DM2: estimate {dm2[:24]}" in out and "not applied" not in out
