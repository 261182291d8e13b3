"""Issue 20 / 17: the runner loads exactly the products built for its configuration —
the build's manifest, else the pipeline's plan — or refuses with exit 2; never products
of another configuration found by their conditions."""

from __future__ import annotations

import shutil

import pytest
from typer.testing import CliRunner

from morfeo_calib.cli.app import app
from morfeo_calib.config import load_config
from morfeo_calib.config.loader import canonical_json, config_sha256
from morfeo_calib.errors import ProductNotFoundError
from morfeo_calib.pipeline.build import record_manifest
from morfeo_calib.pipeline.registry import default_graph
from morfeo_calib.products.store import Store
from morfeo_calib.runner import loop
from morfeo_calib.runner.loop import GATE_STAGES, ProductKeys, load_products
from tests.conftest import MINI


def _elev(cfg) -> float:
    return 90.0 - cfg.atmosphere.zenith_angle_deg


@pytest.mark.parametrize(
    "edit",
    [
        ("seeing_arcsec: 0.65", "seeing_arcsec: 1.2"),
        (
            "{name: DM2, conjugation_m: 6500,  pitch_m: 1.6, n_modes: 40",
            "{name: DM2, conjugation_m: 6500,  pitch_m: 1.6, n_modes: 30",
        ),
    ],
    ids=["seeing-1.2", "dm2-30-modes"],
)
def test_products_of_another_configuration_are_refused(gate_store, tmp_path, edit):
    text = MINI.read_text()
    assert edit[0] in text
    path = tmp_path / "other.yaml"
    path.write_text(text.replace(*edit))
    cfg = load_config(path)
    with pytest.raises(
        ProductNotFoundError,
        match=r"no products for this configuration "
        r"\(\d+ missing.*run build",
    ):
        load_products(cfg, gate_store, _elev(cfg))
    r = CliRunner().invoke(
        app, ["validate", "--config", str(path), "--store", str(gate_store.root)]
    )
    assert r.exit_code == 2, r.output
    assert "no products for this configuration" in r.output and "Traceback" not in r.output


def test_the_runner_reads_the_manifest_instead_of_planning(
    mini_cfg, gate_store, tmp_path, monkeypatch
):
    store = Store(shutil.copytree(gate_store.root, tmp_path / "copy"))
    elev = _elev(mini_cfg)
    targets = [*GATE_STAGES, "degraded_command_matrix", "projection", "virtual_to_physical"]
    record_manifest(mini_cfg, default_graph(), store, targets, [{"elevation_deg": elev}])
    recorded = store.manifest(config_sha256(mini_cfg), {"elevation_deg": elev})
    assert recorded
    planned = loop.planned_keys(mini_cfg, store, elev)
    assert {p: k for p, k in recorded.items() if p in planned} == planned  # same keys

    def no_planning(*a, **k):
        raise AssertionError("the runner re-planned although the manifest lists the products")

    monkeypatch.setattr(loop, "planned_keys", no_planning)
    products = load_products(mini_cfg, store, elev)
    assert (
        products.keys["command_matrix"]
        == recorded[("command_matrix", canonical_json({"elevation_deg": elev}))]
    )
    assert products.lo is not None and products.truth is not None


def test_a_manifest_key_the_store_lacks_falls_back_to_the_plan(mini_cfg, gate_store):
    keys = ProductKeys(mini_cfg, gate_store, _elev(mini_cfg))
    keys.recorded = {("modal_basis", "{}"): "deadbeef"}  # e.g. removed since
    assert keys.get(("modal_basis", "{}")) == keys.planned()[("modal_basis", "{}")]
    assert keys.missing() >= 0
