"""Every physical validator, and the path each error names."""

from __future__ import annotations

import pytest

from morfeo_calib.config import parse_config
from morfeo_calib.config.validators import is_multiple_or_submultiple
from morfeo_calib.errors import ConfigError
from tests.conftest import MINI, mutated_yaml


def problems_after(mutate) -> list:
    text = mutated_yaml(MINI, mutate)
    with pytest.raises(ConfigError) as exc:
        parse_config(text, "mini.yaml")
    return exc.value.problems


def paths(mutate) -> list[str]:
    return [p.path for p in problems_after(mutate)]


def test_mini_is_valid():
    parse_config(MINI.read_text(), "mini.yaml")


def _set(*keys_and_value):
    *keys, value = keys_and_value

    def mutate(d):
        cur = d
        for k in keys[:-1]:
            cur = cur[k]
        cur[keys[-1]] = value

    return mutate


def _custom_rings(rings):
    def mutate(d):
        d["projection"].update(field="custom", rings=rings)

    return mutate


CASES = [
    # (mutation, expected path, words in the message)
    (
        _set("atmosphere", "cn2_fractions", [0.5, 0.2, 0.15, 0.1]),
        "atmosphere.cn2_fractions",
        "sum to 1",
    ),
    (_set("atmosphere", "wind_speed_m_s", [1.0, 2.0]), "atmosphere.wind_speed_m_s", "entries"),
    (_set("atmosphere", "r0_m", 0.15), "atmosphere", "exactly one"),
    (_set("atmosphere", "heights_m", [0, 2000, 8000, 95000]), "atmosphere.heights_m", "sodium"),
    (_set("lgs", "radius_arcsec", 90.0), "lgs.radius_arcsec", "technical field"),
    (
        _set("lgs", "launch_position_angles_deg", [0, 60]),
        "lgs.launch_position_angles_deg",
        "one entry per LGS",
    ),
    (_set("lgs", "sodium_altitude_m", 15000.0), "reconstruction[2].distance_m", "LGS range"),
    (_set("dms", 2, "conjugation_m", 95000.0), "dms[2].conjugation_m", "LGS range"),
    (_set("ngs", 1, "name", "NGS1"), "ngs[1].name", "duplicate"),
    (_set("ngs", 0, "radius_arcsec", 85.0), "ngs[0].radius_arcsec", "technical field"),
    (_set("wfs", 0, "source", "LGS9"), "wfs[0].source", "unknown guide star"),
    (_set("wfs", 6, "source", "LGS1"), "wfs[6].source", "natural guide star"),
    (_set("wfs", 0, "source", "NGS1"), "wfs[0].source", "needs an LGS"),
    (_set("wfs", 7, "band", "K"), "wfs[7].band", "no magnitude"),
    (_set("wfs", 1, "name", "LGSWFS1"), "wfs[1].name", "duplicate"),
    (_set("wfs", 9, "fov_arcsec", 9.0), "wfs[9].fov_arcsec", "pixel window"),
    (_set("wfs", 9, "frame_rate_hz", 70.0), "wfs[9].frame_rate_hz", "sub-multiple"),
    (_set("wfs", 2, "frame_rate_hz", 1000.0), "wfs[2].frame_rate_hz", "HO loop rate"),
    (
        _set("telescope", "obstruction_ratio", 0.97),
        "wfs[3].illumination_threshold",
        "no subaperture",
    ),
    (_set("dms", 0, "n_modes", 500), "dms[0].n_modes", "actuators can carry"),
    (_set("dms", 1, "name", "M4"), "dms[1].name", "duplicate"),
    (_set("reconstruction", 1, "n_modes", 400), "reconstruction[1].n_modes", "can carry"),
    (_set("reconstruction", 1, "distance_m", 0), "reconstruction", "same distance"),
    (
        _set("reconstruction", 0, "first_mode", 2),
        "reconstruction[0].first_mode",
        "≥ 5 on the lowest layer of an LGS system: tip-tilt and focus",
    ),
    (
        _set("reconstruction", 2, "first_mode", 4),
        "reconstruction[2].first_mode",
        "≥ 7 on the higher layer",
    ),
    (_set("projection", "field", "custom"), "projection.rings", "needs rings"),
    (
        _set(
            "projection",
            "rings",
            [{"radius_arcsec": 0, "n_directions": 1, "weight_per_direction": 1.0}],
        ),
        "projection.rings",
        "field: custom",
    ),
    (
        _custom_rings([{"radius_arcsec": 0, "n_directions": 1, "weight_per_direction": 0.5}]),
        "projection.rings",
        "sum to 1",
    ),
    (
        _custom_rings([{"radius_arcsec": 95, "n_directions": 2, "weight_per_direction": 0.5}]),
        "projection.rings[0].radius_arcsec",
        "technical field",
    ),
    (
        _set(
            "loops",
            {
                "lo": {
                    "rate_hz": 300,
                    "delay_frames": 2,
                    "controller": {"kind": "integrator", "gain": 0.3},
                    "focus_controller": {"kind": "integrator", "gain": 0.3},
                }
            },
        ),
        "loops.lo.rate_hz",
        "sub-multiple",
    ),
    (
        _set(
            "loops",
            {
                "ref": {
                    "rate_hz": 100,
                    "delay_frames": 2,
                    "controller": {
                        "kind": "iir",
                        "gain": 0.1,
                        "zeros": [0.1, 0.2, 0.3],
                        "poles": [1.0, 0.9],
                    },
                }
            },
        ),
        "loops.ref.controller.zeros",
        "not causal",
    ),
    (
        _set(
            "loops",
            {
                "ref": {
                    "rate_hz": 100,
                    "delay_frames": 2,
                    "controller": {"kind": "iir", "gain": 0.1, "zeros": [0.5], "poles": [1.2]},
                }
            },
        ),
        "loops.ref.controller.poles[0]",
        "unit circle",
    ),
    (
        _set("misregistration", {"parameters": ["shift_x", "shift_x"]}),
        "misregistration.parameters",
        "each parameter once",
    ),
    (
        _set("misregistration", {"probe_modes": {"M4": [5, 6, 80]}}),
        "misregistration.probe_modes.M4",
        "outside M4's controlled modes 2..71",
    ),
    (
        _set("misregistration", {"probe_modes": {"DM2": [7]}}),
        "misregistration.probe_modes.DM2",
        "at least two distinct",
    ),
    (
        _set("misregistration", {"probe_modes": {"DM7": [7, 8]}}),
        "misregistration.probe_modes.DM7",
        "no DM of that name",
    ),
    (
        _set("misregistration", {"recentre_beyond_pitch": 2.0, "capture_range_pitch": 1.0}),
        "misregistration.recentre_beyond_pitch",
        "below capture_range_pitch",
    ),
    (
        _set("validation", {"steps": 100, "settle_frames": 100}),
        "validation.settle_frames",
        "below steps",
    ),
    (
        _set("validation", {"true_dm_misregistration": {"DM9": {"shift_x_m": 0.1}}}),
        "validation.true_dm_misregistration.DM9",
        "no DM of that name",
    ),
    (_set("ncpa", "elevation_nodes_deg", [50.0, 40.0]), "ncpa.elevation_nodes_deg", "increasing"),
    (_set("ncpa", "sodium_altitude_nodes_m", [9e4]), "ncpa.sodium_altitude_nodes_m", "two"),
    (_set("ncpa", "derotation_step_deg", 7.0), "ncpa.derotation_step_deg", "divide 360"),
    (_set("ncpa", "derotation_step_deg", 180.0), "ncpa.derotation_step_deg", "at least 3"),
    (_set("ncpa", "lgs_terms", [{"noll": 5}, {"noll": 5}]), "ncpa.lgs_terms", "at most once"),
    (_set("ncpa", "ref_terms", [{"noll": 30, "x_nm": 1.0}]), "ncpa.ref_terms[0].noll", "≤ basis"),
    (_set("ncpa", "lgs_table_path", "lgs.h5"), "ncpa.lgs_table_path", "go together"),
    (
        _set("ncpa", "ref_gain", {"r_magnitudes": [17.0, 16.0]}),
        "ncpa.ref_gain.r_magnitudes",
        "strictly increasing",
    ),
]


@pytest.mark.parametrize("mutate, path, words", CASES, ids=[c[1] for c in CASES])
def test_each_validator_names_its_field(mutate, path, words):
    probs = problems_after(mutate)
    hits = [p for p in probs if p.path == path]
    assert hits, f"no problem at {path}; got {[(p.path, p.message) for p in probs]}"
    assert any(words in p.message for p in hits), [p.message for p in hits]


STRUCTURAL = [
    (_set("lgs", "radius_arcsec", -45.0), "lgs.radius_arcsec", "greater than 0"),
    (_set("telescope", "diameter_m", "big"), "telescope.diameter_m", "valid number"),
    (_set("telescope", "colour", "red"), "telescope.colour", "unknown key"),
    (lambda d: d.pop("atmosphere"), "atmosphere", "missing"),
    (lambda d: d["wfs"][0].pop("n_subap"), "wfs[0].n_subap", "missing"),
    (_set("wfs", 0, "kind", "pyramid"), "wfs[0].kind", "Input should be"),
    (
        _set(
            "loops",
            {
                "ho": {
                    "rate_hz": 500,
                    "delay_frames": 3,
                    "law": "polc",
                    "controller": {"kind": "integrator", "gain": -1},
                }
            },
        ),
        "loops.ho.controller.gain",
        "greater than 0",
    ),
    (_set("atmosphere", "zenith_angle_deg", 85.0), "atmosphere.zenith_angle_deg", "less than"),
    (
        _set("atmosphere", "cn2_fractions", [0.55, 0.2, 0.15, float("nan")]),
        "atmosphere.cn2_fractions[3]",
        "finite",
    ),
]


@pytest.mark.parametrize("mutate, path, words", STRUCTURAL, ids=[c[1] for c in STRUCTURAL])
def test_structural_errors_name_their_field(mutate, path, words):
    probs = problems_after(mutate)
    hits = [p for p in probs if p.path == path]
    assert hits, [(p.path, p.message) for p in probs]
    assert any(words in p.message for p in hits), [p.message for p in hits]
    assert all(p.line is not None for p in hits if p.has_value)


def test_all_problems_reported_at_once():
    def mutate(d):
        d["lgs"]["radius_arcsec"] = -1
        d["telescope"]["colour"] = "red"
        d["wfs"][0]["n_subap"] = 0

    assert set(paths(mutate)) >= {"lgs.radius_arcsec", "telescope.colour", "wfs[0].n_subap"}


@pytest.mark.parametrize(
    "t, cycle, ok",
    [
        (1e-3, 2e-3, True),
        (2e-3, 2e-3, True),
        (6e-3, 2e-3, True),
        (72e-3, 2e-3, True),
        (3e-3, 2e-3, False),
        (0.7e-3, 2e-3, False),
        (12e-3 / 5, 2e-3, False),
    ],
)
def test_multiple_or_submultiple(t, cycle, ok):
    assert is_multiple_or_submultiple(t, cycle) is ok


def test_seed_integration_times_all_pass():
    # Seed Tables 2 and 3: every listed integration time fits the 2 ms HO cycle.
    for ms in (1, 2, 4, 6, 8, 10, 12, 24, 50, 72):
        assert is_multiple_or_submultiple(ms * 1e-3, 2e-3)


def test_error_lines_point_into_the_file():
    text = MINI.read_text().replace("radius_arcsec: 45.0", "radius_arcsec: -45.0")
    with pytest.raises(ConfigError) as exc:
        parse_config(text, "mini.yaml")
    (p,) = exc.value.problems
    line = text.splitlines()[p.line - 1]
    assert "radius_arcsec: -45.0" in line
    assert p.format("mini.yaml").startswith(f"mini.yaml:{p.line}: lgs.radius_arcsec")


def test_malformed_yaml_and_duplicates():
    with pytest.raises(ConfigError) as exc:
        parse_config("name: [unclosed\n", "x.yaml")
    assert "malformed YAML" in exc.value.problems[0].message
    with pytest.raises(ConfigError) as exc:
        parse_config("name: a\nname: b\n", "x.yaml")
    assert "duplicate key 'name'" in exc.value.problems[0].message
    assert exc.value.problems[0].line == 2
    with pytest.raises(ConfigError) as exc:
        parse_config("- a\n- b\n", "x.yaml")
    assert "mapping" in exc.value.problems[0].message


def _lo_at_1khz(d):
    """The seed's bright-NGS case: LO WFS and loop at 1 kHz (1 ms), d = 3 frames."""
    for w in d["wfs"]:
        if w["kind"] == "lo":
            w["frame_rate_hz"] = 1000.0
    d.setdefault("loops", {})["lo"] = {
        "rate_hz": 1000,
        "delay_frames": 3,
        "controller": {"kind": "iir", "gain": 0.3},
        "focus_controller": {"kind": "integrator", "gain": 0.2},
    }


def test_lo_at_1_khz_is_accepted():
    """Issue 30: the seed's bright-NGS setting — 1 ms LO frames (Table 2: H ≤ 15), a
    sub-multiple of the 2 ms HO cycle, the LO loop at f_max = 1 kHz — is valid (the runner
    ticks twice per HO frame, runner/ngs_sensors.ticks_per_ho_frame)."""
    cfg = parse_config(mutated_yaml(MINI, _lo_at_1khz), "mini.yaml")
    assert cfg.loops.lo.rate_hz == 1000.0
    assert {w.frame_rate_hz for w in cfg.wfs if w.kind == "lo"} == {1000.0}


@pytest.mark.parametrize(
    ("rate_hz", "ok"),
    [(1000.0, True), (1500.0, True), (2000.0, True), (1200.0, False), (750.0, False)],
)
def test_lo_rates_are_the_ho_rate_times_or_over_an_integer(rate_hz, ok):
    """LO WFS and loop periods must be integer multiples or sub-multiples of the HO cycle
    (seed Sec. "Integration Time Optimization"): 1, 0.667 and 0.5 ms pass, 0.833 and
    1.333 ms do not."""

    def mutate(d):
        _lo_at_1khz(d)
        for w in d["wfs"]:
            if w["kind"] == "lo":
                w["frame_rate_hz"] = rate_hz
        d["loops"]["lo"]["rate_hz"] = rate_hz

    if ok:
        parse_config(mutated_yaml(MINI, mutate), "mini.yaml")
        return
    paths = {p.path for p in problems_after(mutate)}
    assert "loops.lo.rate_hz" in paths and "wfs[6].frame_rate_hz" in paths


def test_ref_faster_than_the_ho_loop_is_refused():
    """The Ref loop and WFSs stay on whole HO cycles (seed: 10-100 Hz)."""

    def mutate(d):
        ref = [w for w in d["wfs"] if w["kind"] == "ref"]
        ref[0]["frame_rate_hz"] = 1000.0
        d.setdefault("loops", {})["ref"] = {
            "rate_hz": 1000,
            "delay_frames": 2,
            "controller": {"kind": "integrator", "gain": 6e-4},
        }

    by_path = {p.path: p.message for p in problems_after(mutate)}
    assert "faster than the HO loop" in by_path["loops.ref.rate_hz"]
    assert any("shorter than the HO cycle" in m for k, m in by_path.items() if k.startswith("wfs["))


@pytest.mark.parametrize("loop", ["ho", "lo", "ref"])
def test_delay_below_one_frame_is_refused(loop):
    def mutate(d):
        from morfeo_calib.config.models import Loops

        base = Loops().model_dump(mode="json")[loop]
        base["delay_frames"] = 0.5
        d.setdefault("loops", {})[loop] = base
        d["loops"]["allow_sensitivity_violation"] = True

    probs = problems_after(mutate)
    assert [p.path for p in probs] == [f"loops.{loop}.delay_frames"]
    assert "below one frame" in probs[0].message


def test_seed_lo_and_ref_integration_times_are_accepted():
    """Tables 2-3 with the 2 ms HO cycle: 2, 4, 6, 8 ms LO (incommensurate sets run, the
    fusion takes rational period ratios) and 10-72 ms Ref frames are valid."""

    def mutate(d):
        lo = [w for w in d["wfs"] if w["kind"] == "lo"]
        for w, t in zip(lo, (4, 6, 8), strict=True):
            w["frame_rate_hz"] = 1e3 / t
        ref = [w for w in d["wfs"] if w["kind"] == "ref"]
        for w, t in zip(ref, (12, 50, 72), strict=True):
            w["frame_rate_hz"] = 1e3 / t

    parse_config(mutated_yaml(MINI, mutate), "mini.yaml")


def test_ngs_centroiding_windows_name_ngs_wfs_and_fit_their_pixels():
    def lgs_window(d):
        d["ngs_centroiding"] = {"window_pixels": {d["wfs"][0]["name"]: 3}}

    probs = problems_after(lgs_window)
    assert [p.path for p in probs] == ["ngs_centroiding.window_pixels.LGSWFS1"]
    assert "not an NGS WFS" in probs[0].message

    def too_big(d):
        d["ngs_centroiding"] = {"window_pixels": {"LOWFS1": 10_000}}

    probs = problems_after(too_big)
    assert [p.path for p in probs] == ["ngs_centroiding.window_pixels.LOWFS1"]
    assert "larger than" in probs[0].message

    def no_sky(d):
        d["ngs_centroiding"] = {"sky_mag_arcsec2": {"V": 21.7}}

    assert "ngs_centroiding.sky_mag_arcsec2" in paths(no_sky)

    def fine(d):
        d["ngs_centroiding"] = {"window_pixels": {"LOWFS1": 5, "REFWFS1": 6}}

    cfg = parse_config(mutated_yaml(MINI, fine), "mini.yaml")
    assert cfg.ngs_centroiding.window_pixels == {"LOWFS1": 5, "REFWFS1": 6}
