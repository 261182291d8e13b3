"""Gate figures say what they show: configuration, elevation, seed, wavelength, verdict;
the guide stars and the science field on the Strehl map; the settling cut stated."""

from __future__ import annotations

import math

import pytest

from morfeo_calib.config.derived import lgs_sources, ngs_sources
from morfeo_calib.runner.checks import check
from morfeo_calib.runner.gate import GateReport, GateThresholds
from morfeo_calib.runner.report import gate_figures, write_figures

pytest.importorskip("matplotlib")

ARCSEC = math.pi / 180 / 3600


def _report(passed: bool) -> GateReport:
    dirs = [
        {"theta_arcsec": [x, y], "in_field": abs(x) < 40, "strehl_k_tt_removed": 0.1 + 0.01 * i}
        for i, (x, y) in enumerate([(0, 0), (20, 0), (0, 20), (60, 0)])
    ]
    metrics = {
        "directions": dirs,
        "time_s": [0.002 * k for k in range(50)],
        "field_wfe_tt_removed_nm_series": [300.0 - k for k in range(50)],
        "field_open_loop_wfe_tt_removed_nm": 500.0,
        "settle_frames": 20,
        "modal_psd": {"frequency_hz": [0.0, 1.0, 2.0], "dms": {"M4": [1.0, 2.0, 3.0]}},
    }
    run = {"config": "mini", "elevation_deg": 60.0, "seed": 3, "rate_hz": 500.0}
    c = check("field_residual_ratio", 0.5 if passed else 0.9, 0.85, "<=")
    return GateReport(checks=(c,), metrics=metrics, run=run, thresholds=GateThresholds())


@pytest.mark.parametrize("passed", [True, False])
def test_every_title_names_config_elevation_seed_and_verdict(passed):
    figs = gate_figures(_report(passed))
    assert set(figs) == {"_strehl.png", "_residual.png", "_modal_psd.png"}
    for fig in figs.values():
        title = fig.axes[0].get_title()
        assert "mini" in title and "60°" in title and "seed 3" in title
        assert ("passed" if passed else "FAILED") in title
    assert "2.2 µm" in figs["_strehl.png"].axes[0].get_title()


def test_strehl_map_overlays_the_guide_stars_and_the_science_field(mini_cfg):
    fig = gate_figures(_report(True), mini_cfg)["_strehl.png"]
    ax = fig.axes[0]
    points = [tuple(map(tuple, col.get_offsets())) for col in ax.collections]
    lgs = {
        (round(s.theta_x / ARCSEC, 6), round(s.theta_y / ARCSEC, 6)) for s in lgs_sources(mini_cfg)
    }
    ngs = {
        (round(s.theta_x / ARCSEC, 6), round(s.theta_y / ARCSEC, 6)) for s in ngs_sources(mini_cfg)
    }
    drawn = {(round(x, 6), round(y, 6)) for col in points for x, y in col}
    assert lgs <= drawn and ngs <= drawn
    labels = [t.get_text() for t in ax.texts]
    assert all(s.name in labels for s in lgs_sources(mini_cfg) + ngs_sources(mini_cfg))
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("science field" in t for t in legend)
    assert any("outside field" in t for t in legend)


def test_residual_figure_states_the_settling_cut(tmp_path):
    figs = gate_figures(_report(True))
    ax = figs["_residual.png"].axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("settling cut: 20 frames (0.04 s)" in t for t in legend)
    paths = write_figures(_report(True), tmp_path / "gate")
    assert sorted(p.name for p in paths) == [
        "gate_modal_psd.png",
        "gate_residual.png",
        "gate_strehl.png",
    ]
    assert all(p.stat().st_size > 0 for p in paths)
