"""Issue 8 end to end, through the CLI: a telescope whose M4 is truly shifted by half an
actuator pitch (0.4 m on mini) while the products assume it is not.

1. ``build`` then ``validate``: the gate fails on the per-DM interaction check of M4;
2. ``misreg estimate --from-runner``: the runner measures the probe-mode interaction
   matrices by push-pull on its independent model (noise on), SPRINT estimates the shift;
3. ``build`` applies the estimate (0.5 pitch > the 0.1-pitch threshold) and regenerates
   the products that depend on the DM placement (the reconstructors stay cached);
   ``validate`` passes.

The store starts as a copy of the session's gate store (the products of ``GATE_STAGES``
for mini: the shifted telescope is a ``validation`` field, which no product reads, so the
keys are the same), and ``build`` is asked for the gate's stages — what ``validate`` and
the estimate read; the DM-placement rebuild is the same whatever else is in the store.
"""

from __future__ import annotations

import json
import shutil

import pytest

from morfeo_calib.products.store import Store
from morfeo_calib.runner.loop import GATE_STAGES
from tests.conftest import MINI, mutated_yaml
from tests.integration.test_cli_config import run

SHIFT_M = 0.4  # half of M4's 0.8 m pitch


@pytest.fixture(scope="module")
def shifted_config(tmp_path_factory):
    def mutate(d):
        d["validation"] = {"true_dm_misregistration": {"M4": {"shift_x_m": SHIFT_M}}}

    path = tmp_path_factory.mktemp("cfg") / "mini_m4_shifted.yaml"
    path.write_text(mutated_yaml(MINI, mutate))
    return path


def test_gate_fails_then_estimate_and_rebuild_make_it_pass(shifted_config, gate_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(gate_store.root, store)
    cfg = ["--config", str(shifted_config), "--store", str(store)]
    r = run("build", *GATE_STAGES, *cfg)
    assert r.returncode == 0, r.stderr + r.stdout
    assert "0 built" in r.stdout  # the copied products are this configuration's

    before = tmp_path / "before.json"
    r = run("validate", *cfg, "--report", str(before))
    assert r.returncode == 1, r.stdout + r.stderr
    checks = {c["name"]: c for c in json.loads(before.read_text())["checks"]}
    assert not checks["dm_interaction_M4"]["passed"]

    r = run("misreg", "estimate", *cfg, "--from-runner", "--seed", "3")
    assert r.returncode == 0, r.stdout + r.stderr
    entries = Store(store).entries("misregistration")
    assert len(entries) == 1
    est = Store(store).read(entries[0].key)
    assert est.metadata["valid"]
    m4 = est.metadata["dms"]["M4"]
    assert m4["shift_x_m"] == pytest.approx(SHIFT_M, abs=0.02 * 0.8)  # 2 % of a pitch
    assert abs(m4["shift_y_m"]) < 0.02 * 0.8

    counts = {t: len(Store(store).entries(t)) for t in ("interaction", "reconstructor")}
    r = run("build", *GATE_STAGES, *cfg)
    assert r.returncode == 0, r.stderr + r.stdout
    assert "M4" in r.stdout and "applied" in r.stdout
    # only what depends on the DM placement is rebuilt: a new D_DM, the same reconstructors
    assert len(Store(store).entries("interaction")) == counts["interaction"] + 1
    assert len(Store(store).entries("reconstructor")) == counts["reconstructor"]

    after = tmp_path / "after.json"
    r = run("validate", *cfg, "--report", str(after))
    assert r.returncode == 0, r.stdout + r.stderr
    checks = {c["name"]: c for c in json.loads(after.read_text())["checks"]}
    assert checks["dm_interaction_M4"]["passed"]
    assert checks["dm_interaction_M4"]["value"] < 0.06
