"""The runner's LO loop from the products (runner/lo_loop.py): multirate LO WFS frames,
the look-up table's reconstructor per validity pattern, the complementary tip-tilt
filter, on the mini products with the HO loop closed."""

from __future__ import annotations

import numpy as np
import pytest

from morfeo_calib.runner.loop import LinearController, run_loop
from morfeo_calib.runner.masked_controller import MaskedController
from morfeo_calib.runner.physical_model import PhysicalModel, RunnerOptions

STEPS = 400


def _run(cfg, products, inhibit=(), seed=0, **kw):
    pm = PhysicalModel(cfg, seed=seed, options=RunnerOptions(duration_s=STEPS / 500.0))
    for name in inhibit:
        pm.inhibit(name)
    return run_loop(pm, products, STEPS, truth_loop=False, **kw)


def _tt_ratio(r) -> float:
    """Field RMS of the closed-loop science tip-tilt over the open-loop one."""
    return r.field_mean(r.tip_tilt_nm) / r.field_mean(r.open_loop_tip_tilt_nm)


def test_masked_controller_is_the_difference_equation_and_holds():
    """The runner's one controller class against scipy's lfilter of the ramped input."""
    from scipy.signal import lfilter

    rng = np.random.default_rng(1)
    num, den, ramp = np.array([0.4, -0.52, 0.153]), np.array([1.0, -1.995, 0.995]), [0, 0.5, 1]
    a = MaskedController(num, den, 3, ramp)
    assert LinearController is MaskedController
    e = rng.normal(size=(30, 3))
    g = np.minimum(np.arange(30), 2)[:, None] * 0.5
    out = np.array([a.step(ek).copy() for ek in e])
    np.testing.assert_allclose(out, lfilter(num, den, g * e, axis=0), rtol=1e-10, atol=1e-13)
    before = a.command.copy()
    after = a.step(rng.normal(size=3), np.array([True, False, True]))
    assert after[1] == before[1] and after[0] != before[0]
    # a channel held while the others step continues its own difference equation
    b = MaskedController(num, den, 2)
    x = rng.normal(size=(20, 2))
    ys = [b.step(xk, np.array([True, k % 2 == 0])).copy() for k, xk in enumerate(x)]
    np.testing.assert_allclose(ys[-1][1], lfilter(num, den, x[::2, 1])[-1], rtol=1e-10)
    # hold(): nothing moves but the ramp position
    c = MaskedController(num, den, 1, ramp)
    c.step(np.ones(1))
    held = c.hold().copy()
    np.testing.assert_array_equal(c.command, held)
    assert c.frames[0] == 2


def test_lo_loop_of_the_products_corrects_the_field_tip_tilt(mini_cfg, ngs_loop_products):
    assert ngs_loop_products.lo is not None
    r = _run(mini_cfg, ngs_loop_products)
    assert r.ngs["lo_loop"] == "products"
    # LOWFS3 (250 Hz) delivers every second HO frame: both LUT patterns, alternately.
    assert r.ngs["lo_patterns"] == {"110": STEPS // 2, "111": STEPS // 2}
    assert not r.diverged and r.command_growth < 2.0 and r.residual_growth < 2.0
    # Measured, seed 0: 0.40 (the legacy runner tip-tilt loop: 0.52; no LO loop: 1.00).
    assert _tt_ratio(r) < 0.5
    off = _run(mini_cfg, ngs_loop_products, ngs_tip_tilt=False)
    assert _tt_ratio(off) > 0.9


@pytest.mark.parametrize(("lost", "patterns"), [("LOWFS3", {"110"}), ("LOWFS1", {"010", "011"})])
def test_a_lost_ngs_uses_the_remaining_sensors_pattern(mini_cfg, ngs_loop_products, lost, patterns):
    r = _run(mini_cfg, ngs_loop_products, inhibit=(lost,))
    assert set(r.ngs["lo_patterns"]) == patterns
    assert not r.diverged and r.command_growth < 2.0 and r.residual_growth < 2.0
    # Measured, seed 0: 0.60 (LOWFS3 lost), 0.58 (LOWFS1 lost); all three: 0.40.
    assert _tt_ratio(r) < 0.7, _tt_ratio(r)


def _lo_rates_cfg(cfg, periods_ms, loop_rate_hz):
    """``cfg`` with LOWFS1/2/3 at these frame periods and the LO loop at ``loop_rate_hz``."""
    from morfeo_calib.config import parse_config
    from tests.conftest import MINI, mutated_yaml

    def mutate(d):
        lo = [w for w in d["wfs"] if w["kind"] == "lo"]
        for w, t in zip(lo, periods_ms, strict=True):
            w["frame_rate_hz"] = 1e3 / t
        d.setdefault("loops", {}).setdefault("lo", dict(cfg.loops.lo.model_dump()))
        d["loops"]["lo"]["rate_hz"] = loop_rate_hz

    return parse_config(mutated_yaml(MINI, mutate), "mini.yaml")


def _lo_products_at(products, rate_hz):
    from dataclasses import replace

    lo = products.lo
    return replace(products, lo=replace(lo, tip_tilt=replace(lo.tip_tilt, rate_hz=rate_hz)))


@pytest.mark.parametrize("periods", [(4, 4, 6), (4, 6, 8)])
def test_incommensurate_lo_periods_fuse_every_sensor(mini_cfg, ngs_loop_products, periods):
    """Seed Tables 2-3 pairs such as 4/6 ms: no sensor is dropped from the fusion (the
    slow ones enter the complementary filter with the period ratios 1.5 and 2)."""
    from morfeo_calib.multirate.complementary import ComplementaryFilter
    from morfeo_calib.runner.lo_loop import LOLoop

    cfg = _lo_rates_cfg(mini_cfg, periods, 250.0)
    pm = PhysicalModel(cfg, seed=0, options=RunnerOptions(duration_s=0.2))
    lo = LOLoop(pm, _lo_products_at(ngs_loop_products, 250.0).lo, 500.0)
    geo = np.zeros(sum(s.stop - s.start for s in pm.slope_slices.values()))
    for _ in range(48):
        lo.step(geo)
    _, fast, slow = lo._groups
    assert fast == (True, True, False) if periods[1] == 4 else (True, False, False)
    assert isinstance(lo._tt, ComplementaryFilter)
    assert sorted(slow) == ([2] if periods[1] == 4 else [1, 2])
    ratios = [t / periods[0] for t in periods if t != periods[0]]
    assert lo._tt.slow_periods_frames == tuple(ratios)
    # every LO cycle has its fast frames; each slow frame is used once it arrived
    assert lo.cycles == 24
    fresh3 = sum(n for p, n in lo.pattern_counts.items() if p[2])
    assert fresh3 == 48 * 2 // periods[2]


def test_4_4_6_ms_lo_set_closes_the_loop(mini_cfg, ngs_loop_products):
    cfg = _lo_rates_cfg(mini_cfg, (4, 4, 6), 250.0)
    r = _run(cfg, _lo_products_at(ngs_loop_products, 250.0))
    assert r.ngs["lo_loop"] == "products"
    assert set(r.ngs["lo_patterns"]) == {"110", "111"}
    assert r.ngs["lo_patterns"]["111"] == STEPS // 3
    assert not r.diverged and r.command_growth < 2.0 and r.residual_growth < 2.0
    assert _tt_ratio(r) < 0.7, _tt_ratio(r)


def test_every_lo_pattern_forced_for_a_segment_and_judged_on_its_own(mini_cfg, ngs_loop_products):
    """The gate's pattern run (runner/pattern_checks.py): each of the 7 LO validity
    patterns forced for 30 frames selects its own LUT matrix; correct products pass every
    segment (threshold 2: no pattern's loop may amplify the tip-tilt its own sensors see);
    a sign-flipped matrix of the LOWFS3-only pattern (never met in a normal run: LOWFS1/2
    always deliver) fails in its segment."""
    import dataclasses

    from morfeo_calib.runner.pattern_checks import lo_pattern_checks, pattern_schedule

    settle, seg = 80, 30
    sched = pattern_schedule(3, settle, seg)
    assert [s for s, _ in sched] == [80, 110, 140, 170, 200, 230, 260]
    steps = settle + 7 * seg

    def run(products):
        pm = PhysicalModel(mini_cfg, seed=0, options=RunnerOptions(duration_s=steps / 500.0))
        return lo_pattern_checks(pm, products, settle=settle, segment=seg, threshold=2.0)

    checks, fig = run(ngs_loop_products)
    assert len(checks) == 7 and all(c.passed for c in checks), [c.describe() for c in checks]
    assert set(fig["cycles"]) == {"111", "110", "101", "100", "011", "010", "001"}
    assert fig["cycles"]["001"] == seg // 2  # LOWFS3 alone, at 250 Hz
    lo = ngs_loop_products.lo
    mats = {**lo.matrices, (False, False, True): -lo.matrices[(False, False, True)]}
    bad = dataclasses.replace(ngs_loop_products, lo=dataclasses.replace(lo, matrices=mats))
    checks, _ = run(bad)
    failed = {c.name for c in checks if not c.passed}
    assert "lo_pattern_001_tip_tilt_ratio" in failed
    assert {c.name: c.value for c in checks}["lo_pattern_001_tip_tilt_ratio"] > 3.0


def test_lo_loop_at_1_khz_ticks_twice_per_ho_frame(mini_cfg, ngs_loop_products):
    """Issue 30: 1 ms LO frames (seed Table 2, bright NGSs) beside the 2 ms HO cycle: the
    LO loop steps twice per HO frame; LOWFS1/2 (1 kHz) deliver every tick, LOWFS3
    (500 Hz) every second; forced patterns stay scheduled in HO frames."""
    from morfeo_calib.runner.lo_loop import LOLoop
    from morfeo_calib.runner.ngs_sensors import PatternSchedule

    cfg = _lo_rates_cfg(mini_cfg, (1, 1, 2), 1000.0)
    pm = PhysicalModel(cfg, seed=0, options=RunnerOptions(duration_s=0.2))
    sched = PatternSchedule([(10, (True, False, True))], record=True)
    lo = LOLoop(pm, _lo_products_at(ngs_loop_products, 1000.0).lo, 500.0, sched, 2)
    assert lo.bank.periods == [1, 1, 2] and lo.cycle == 1
    geo = np.zeros(sum(s.stop - s.start for s in pm.slope_slices.values()))
    for _ in range(48):  # 24 HO frames
        lo.step(geo)
    assert lo.cycles == 48
    assert sched.frames == list(range(24))  # observed once per HO frame
    # HO frames 0-9 (ticks 0-19) free; from HO frame 10 on (tick 20) LOWFS2 is masked
    assert lo.pattern_counts == {(True, True, False): 10, (True, True, True): 10,
                                 (True, False, False): 14, (True, False, True): 14}  # fmt: skip


@pytest.mark.slow
def test_lo_patterns_at_1_khz_pass_and_reject_more(mini_cfg, ngs_loop_products):
    """The gate's pattern run (runner/pattern_checks.py) on the 1 kHz LO loop: every
    pattern passes, with twice the LO cycles of the 500 Hz loop. The same filters (gains
    and delays in LO frames) at twice the rate have |S_1k(f)| = |S_500(f/2)| (the
    analysis: twice the rejection bandwidth in Hz), so a single fast sensor's pattern
    (the lo_tip_tilt filter alone) leaves less of the tip-tilt it sees. Noise-free:
    measured 100: 0.043 → 0.018, 010: 0.033 → 0.016 (with noise 1 ms frames of these
    H ≈ 16 stars are noisier: the seed keeps 1 ms for H ≤ 15)."""
    from morfeo_calib.control.analysis import rejection_bandwidth_hz
    from morfeo_calib.control.transfer import TransferFunction
    from morfeo_calib.runner.pattern_checks import lo_pattern_checks

    settle, seg = 80, 30
    steps = settle + 7 * seg
    out = {}
    for periods, rate in (((2, 2, 4), 500.0), ((1, 1, 2), 1000.0)):
        cfg = _lo_rates_cfg(mini_cfg, periods, rate)
        opts = RunnerOptions(duration_s=steps / 500.0, noise=False)
        pm = PhysicalModel(cfg, seed=0, options=opts)
        out[rate] = lo_pattern_checks(pm, _lo_products_at(ngs_loop_products, rate),
                                      settle=settle, segment=seg, threshold=2.0)  # fmt: skip
    checks, fig = out[1000.0]
    assert len(checks) == 7 and all(c.passed for c in checks), [c.describe() for c in checks]
    assert fig["cycles"] == {k: 2 * n for k, n in out[500.0][1]["cycles"].items()}
    tt = ngs_loop_products.lo.tip_tilt
    tf = TransferFunction(np.asarray(tt.num), np.asarray(tt.den))
    bw = [rejection_bandwidth_hz(tf, tt.delay_frames, r) for r in (500.0, 1000.0)]
    assert bw[1] == pytest.approx(2 * bw[0])
    ratio = {r: {c.name: c.value for c in out[r][0]} for r in out}
    for p in ("100", "010"):
        name = f"lo_pattern_{p}_tip_tilt_ratio"
        assert ratio[1000.0][name] < 0.7 * ratio[500.0][name], (p, ratio)


def test_ticks_per_ho_frame():
    from morfeo_calib.runner.ngs_sensors import ticks_per_ho_frame

    assert ticks_per_ho_frame([500.0, 250.0, 100.0], 500.0) == 1
    assert ticks_per_ho_frame([1000.0, 500.0], 500.0) == 2
    assert ticks_per_ho_frame([1000.0, 1500.0], 500.0) == 6
    with pytest.raises(ValueError, match="integer multiple"):
        ticks_per_ho_frame([1200.0], 500.0)
