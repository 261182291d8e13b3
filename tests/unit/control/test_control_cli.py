"""``control analyze``: table, JSON and PNG (cli/control_cmd.py)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from morfeo_calib.cli.control_cmd import app
from tests.conftest import MORFEO, mutated_yaml

runner = CliRunner()


def test_table_lists_every_loop_and_figure():
    r = runner.invoke(app, ["analyze", "--config", str(MORFEO)])
    assert r.exit_code == 0, r.output
    for word in (
        "HO",
        "LO tip-tilt",
        "LO focus",
        "Ref",
        "‖S‖∞",
        "gain margin [dB]",
        "phase margin [deg]",
        "−3 dB bandwidth [Hz]",
        "max stable gain",
    ):
        assert word in r.output
    assert "1.838" in r.output and "0.618" in r.output  # HO ‖S‖∞ and max gain


def test_json_output():
    r = runner.invoke(app, ["analyze", "--config", str(MORFEO), "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output)
    assert set(doc) == {"ho", "lo_tip_tilt", "lo_focus", "ref"}
    assert doc["ho"]["sensitivity_peak"] == pytest.approx(1.8383, abs=1e-4)
    assert doc["lo_focus"]["max_stable_gain"] == pytest.approx(1.0, rel=1e-9)
    assert doc["ref"]["rate_hz"] == 100.0
    assert doc["lo_tip_tilt"]["robust_gain_min"] > 0


def test_png_is_written(tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "plots" / "tf.png"
    r = runner.invoke(app, ["analyze", "--config", str(MORFEO), "--png", str(out)])
    assert r.exit_code == 0, r.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_invalid_config_exits_2(tmp_path):
    def mutate(d):
        d["loops"]["ho"]["controller"]["gain"] = 0.5

    bad = tmp_path / "bad.yaml"
    bad.write_text(mutated_yaml(MORFEO, mutate))
    r = runner.invoke(app, ["analyze", "--config", str(bad)])
    assert r.exit_code == 2


def test_table_has_noise_variance_gain_and_gain_bands():
    r = runner.invoke(app, ["analyze", "--config", str(MORFEO)])
    assert r.exit_code == 0, r.output
    for word in ("noise variance gain", "stable gains", "all bands ‖S‖∞ < 2", "0.2468"):
        assert word in r.output, word
    # MORFEO's LO WFSs run at 500/500/250 Hz: the complementary filter is analysed
    assert "g_track = 0.02" in r.output


def test_store_analysis_of_the_products(gate_store):
    from tests.conftest import MINI

    args = ["analyze", "--config", str(MINI), "--store", str(gate_store.root)]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "worst-mode ‖S‖∞" in r.output and "unstable modes" in r.output
    r = runner.invoke(app, [*args, "--json"])
    doc = json.loads(r.output)
    ho = doc["products"]["ho"]
    assert ho["n_modes"] == 150 and ho["n_unstable"] == 0
    assert ho["worst_sensitivity_peak"] == pytest.approx(doc["ho"]["sensitivity_peak"], rel=0.01)
    assert doc["ho"]["noise_variance_gain"] == pytest.approx(0.24675, rel=1e-4)


def test_store_without_products_is_a_clear_error(tmp_path):
    from tests.conftest import MINI

    (tmp_path / "empty").mkdir()
    r = runner.invoke(app, ["analyze", "--config", str(MINI), "--store", str(tmp_path / "empty")])
    assert r.exit_code != 0 and "Traceback" not in r.output


def test_analysis_figure_spans_the_useful_band():
    """From a thousandth of the slowest loop's rate to the fastest loop's Nyquist — not
    micro-hertz, where every loop is an integrator slope."""
    pytest.importorskip("matplotlib")
    from morfeo_calib.cli.control_cmd import loop_figure
    from morfeo_calib.config import load_config

    cfg = load_config(MORFEO)
    fig = loop_figure(cfg.loops, lo_multirate=False)
    rates = [cfg.loops.ho.rate_hz, cfg.loops.lo.rate_hz, cfg.loops.ref.rate_hz]
    for ax in fig.axes:
        lo, hi = ax.get_xlim()
        assert lo == pytest.approx(min(rates) / 1000) and hi == pytest.approx(max(rates) / 2)


def test_an_unstable_loop_reports_no_bandwidth(tmp_path):
    """Issue 30: g = 1.5 on the HO plant z⁻³ is unstable (z³ − z² + 1.5 has a root outside
    the unit circle; the limit is 0.618): no −3 dB bandwidth (JSON null, the table says
    unstable), the stable loops keep theirs."""
    import numpy as np

    assert max(abs(np.roots([1.0, -1.0, 0.0, 1.5]))) > 1.0

    def mutate(d):
        d["loops"]["ho"]["controller"]["gain"] = 1.5
        d["loops"]["allow_sensitivity_violation"] = True

    cfg = tmp_path / "unstable.yaml"
    cfg.write_text(mutated_yaml(MORFEO, mutate))
    r = runner.invoke(app, ["analyze", "--config", str(cfg), "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output)
    assert doc["ho"]["stable"] is False
    assert doc["ho"]["rejection_bandwidth_hz"] is None
    assert doc["ho"]["sensitivity_peak"] is None  # ‖S‖∞ = ∞
    for key in ("lo_tip_tilt", "lo_focus", "ref"):
        assert doc[key]["stable"] is True
        assert doc[key]["rejection_bandwidth_hz"] > 0
    t = runner.invoke(app, ["analyze", "--config", str(cfg)])
    assert t.exit_code == 0, t.output
    assert "UNSTABLE" in t.output and "— (unstable)" in t.output
    assert "unstable closed loop: HO" in t.output
