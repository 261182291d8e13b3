"""``build --scheduler ADDRESS`` runs the build on an existing dask.distributed cluster
(its nodes as tasks: :mod:`morfeo_calib.pipeline.cluster`)."""

from __future__ import annotations

import pytest

from tests.conftest import MINI
from tests.integration.test_cli_config import run

distributed = pytest.importorskip("distributed")


@pytest.mark.slow
def test_build_on_an_existing_scheduler_matches_the_local_build(tmp_path):
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=True, protocol="tcp", dashboard_address=None
    ) as cluster:
        # The scheduler runs in this process; the CLI connects to it over TCP.
        r = run(
            "build",
            "temporal_filters",
            "modal_bases",
            "--config",
            str(MINI),
            "--store",
            str(tmp_path / "remote"),
            "--scheduler",
            cluster.scheduler_address,
        )
        assert r.returncode == 0, r.stderr + r.stdout
    r = run(
        "build",
        "temporal_filters",
        "modal_bases",
        "--config",
        str(MINI),
        "--store",
        str(tmp_path / "local"),
    )
    assert r.returncode == 0, r.stderr
    from morfeo_calib.products.store import Store

    a = {e.key: e.datasets for e in Store(tmp_path / "remote").entries()}
    b = {e.key: e.datasets for e in Store(tmp_path / "local").entries()}
    assert a == b and len(a) == 2


def test_unreachable_scheduler_is_a_clear_error(tmp_path):
    r = run(
        "build",
        "modal_bases",
        "--config",
        str(MINI),
        "--store",
        str(tmp_path / "s"),
        "--scheduler",
        "tcp://127.0.0.1:9",
    )
    assert r.returncode == 2
    assert "cannot reach the dask scheduler" in r.stderr and "Traceback" not in r.stderr
