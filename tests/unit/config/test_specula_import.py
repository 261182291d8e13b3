"""SPECULA parameter files → our configuration (morfeo_calib.config.specula_import).

Truths: a small hand-written SPECULA-style SCAO file whose every number we know, the
SPECULA semantics of overrides, ``remove`` and simulation indexes, and the MORFEO files
of the SPECULA 1.1.0 source distribution (tests/data/specula, MIT licence), which must
import into a valid configuration with a short list of explained unmapped fields.
"""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from morfeo_calib.config.loader import load_config, parse_config
from morfeo_calib.config.specula_import import (
    SpeculaImportError,
    combine_params,
    import_specula,
    map_specula,
    summarize,
)

DATA = Path(__file__).resolve().parents[2] / "data" / "specula"
EXE = shutil.which("morfeo-calib") or str(Path(sys.executable).parent / "morfeo-calib")

SCAO = """
main:
  class: 'SimulParams'
  root_dir: './calib'
  pixel_pupil: 160
  pixel_pitch: 0.05
  total_time: 1.0
  time_step: 0.001
  zenithAngleInDeg: 20.0

seeing: {class: 'WaveGenerator', constant: 0.8, outputs: ['output']}
wind_speed: {class: 'WaveGenerator', constant: [10.0, 20.0], outputs: ['output']}
wind_direction: {class: 'WaveGenerator', constant: [0, 90], outputs: ['output']}

on_axis_source: &SRC
  class: 'Source'
  polar_coordinates: [0.0, 0.0]
  magnitude: 8
  wavelengthInNm: 750

ngs: {<<: *SRC, polar_coordinates: [10.0, 45.0], magnitude: 9.5, wavelengthInNm: 1650}

atmo:
  class: 'AtmoEvolution'
  simul_params_ref: 'main'
  L0: 30
  heights: [0.0, 8000.0]
  Cn2: [0.7, 0.3]
  inputs: {seeing: 'seeing.output', wind_speed: 'wind_speed.output',
           wind_direction: 'wind_direction.output'}
  outputs: ['layer_list']

prop:
  class: 'AtmoPropagation'
  simul_params_ref: 'main'
  source_dict_ref: ['on_axis_source', 'ngs']
  inputs: {atmo_layer_list: ['atmo.layer_list'], common_layer_list: ['dm.out_layer:-1']}
  outputs: ['out_on_axis_source_ef', 'out_ngs_ef']

sh:
  class: 'SH'
  subap_on_diameter: 8
  subap_wanted_fov: 3.0
  sensor_pxscale: 0.5
  subap_npx: 6
  wavelengthInNm: 1650
  rotAnglePhInDeg: 2.5
  inputs: {in_ef: 'prop.out_ngs_ef'}
  outputs: ['out_i']

detector:
  class: 'CCD'
  simul_params_ref: 'main'
  size: [48, 48]
  dt: 0.002
  bandw: 300
  photon_noise: True
  readout_noise: True
  readout_level: 1.5
  quantum_eff: 0.6
  inputs: {in_i: 'sh.out_i'}
  outputs: ['out_pixels']

slopec:
  class: 'ShSlopec'
  subapdata_object: 'scao_subaps'
  inputs: {in_pixels: 'detector.out_pixels'}
  outputs: ['out_slopes']

rec:
  class: 'Modalrec'
  recmat_object: 'scao_rec'
  inputs: {in_slopes: 'slopec.out_slopes'}
  outputs: ['out_modes']

control:
  class: 'Integrator'
  int_gain: [0.4]
  delay: 1
  inputs: {delta_comm: 'rec.out_modes'}
  outputs: ['out_comm']

ifunc: {class: 'IFunc', type_str: 'zonal', n_act: 10, npixels: 160}

dm:
  class: 'DM'
  simul_params_ref: 'main'
  ifunc_ref: 'ifunc'
  nmodes: 50
  height: 0
  inputs: {in_command: 'control.out_comm'}
  outputs: ['out_layer']
"""


def _scao() -> dict:
    return yaml.safe_load(SCAO)


def test_scao_maps_every_number():
    r = map_specula(_scao(), name="scao")
    c = r.config
    assert c["telescope"]["diameter_m"] == pytest.approx(8.0)
    assert c["telescope"]["pupil_samples"] == 160
    atm = c["atmosphere"]
    assert atm["zenith_angle_deg"] == 20.0 and atm["seeing_arcsec"] == 0.8
    assert atm["outer_scale_m"] == 30 and atm["heights_m"] == [0.0, 8000.0]
    assert atm["cn2_fractions"] == [0.7, 0.3] and atm["wind_speed_m_s"] == [10.0, 20.0]
    (w,) = c["wfs"]
    assert w == {
        "name": "sh",
        "kind": "lo",
        "source": "NGS1",
        "n_subap": 8,
        "fov_arcsec": 3.0,
        "pixels_per_subap": 6,
        "pixel_scale_arcsec": 0.5,
        "wavelength_nm": 1650.0,
        "band": "H",
        "frame_rate_hz": pytest.approx(500.0),
        "lenslet_rotation_deg": 2.5,
        "read_noise_e": 1.5,
        "throughput": 0.6,
    }
    assert c["ngs"] == [
        {
            "name": "NGS1",
            "radius_arcsec": 10.0,
            "position_angle_deg": 45.0,
            "magnitudes": {"H": 9.5},
        }
    ]
    (dm,) = c["dms"]
    assert dm["pitch_m"] == pytest.approx(160 * 0.05 / 10) and dm["n_modes"] == 50
    assert dm["first_mode"] == 2 and dm["conjugation_m"] == 0
    assert c["reconstruction"] == [
        {"distance_m": 0.0, "n_modes": 50, "first_mode": 2, "pitch_m": dm["pitch_m"]}
    ]
    # the on-axis source is a science direction, listed with its reason
    assert "on_axis_source" in r.unmapped
    assert "main.total_time" in r.unmapped and "detector.bandw" in r.unmapped


def test_precision_maps_the_working_dtype():
    # SPECULA's global precision is its run option (`specula --precision`, default 1:
    # single), not a file field: the import takes it as an argument
    single = map_specula(_scao(), name="scao")
    assert single.config["compute"] == {"dtype": "float32"}
    assert any(n.startswith("compute.dtype: float32") for n in single.notes)
    double = map_specula(_scao(), name="scao", precision=0)
    assert double.config["compute"] == {"dtype": "float64"}
    assert parse_config(yaml.safe_dump(double.config)).compute.dtype == "float64"
    with pytest.raises(SpeculaImportError, match=r"--precision: 2 is not a SPECULA precision"):
        map_specula(_scao(), name="scao", precision=2)


def test_lgs_asterism_and_polc_loop():
    p = _scao()
    p["lgs1"] = {
        "class": "Source",
        "polar_coordinates": [40.0, 0.0],
        "height": 90000,
        "magnitude": 6,
        "wavelengthInNm": 589,
    }
    p["lgs2"] = {**p["lgs1"], "polar_coordinates": [40.0, 180.0]}
    for k in (1, 2):
        p[f"sh_lgs{k}"] = {
            **p["sh"],
            "wavelengthInNm": 589,
            "subap_wanted_fov": 3.0,
            "inputs": {"in_ef": f"prop.out_lgs{k}_ef"},
        }
        p[f"det_lgs{k}"] = {**p["detector"], "inputs": {"in_i": f"sh_lgs{k}.out_i"}}
        p[f"slopec_lgs{k}"] = {**p["slopec"], "inputs": {"in_pixels": f"det_lgs{k}.out_pixels"}}
    p["tomo"] = {
        "class": "ModalrecImplicitPolc",
        "recmat_object": "r",
        "inputs": {
            "in_slopes_list": ["slopec_lgs1.out_slopes", "slopec_lgs2.out_slopes"],
            "in_commands": "iir_lgs.out_comm:-1",
        },
    }
    p["iir_lgs"] = {
        "class": "IirFilter",
        "iir_filter_data_object": "int0.3_50",
        "delay": 1.0,
        "inputs": {"delta_comm": "tomo.out_modes"},
    }
    r = map_specula(p, name="mcao")
    c = r.config
    assert c["lgs"]["radius_arcsec"] == 40.0 and c["lgs"]["position_angles_deg"] == [0.0, 180.0]
    assert c["lgs"]["sodium_altitude_m"] == 90000 and c["lgs"]["wavelength_nm"] == 589
    kinds = {w["name"]: (w["kind"], w["source"], w["band"]) for w in c["wfs"]}
    assert kinds["sh_lgs1"] == ("lgs", "LGS1", "Na") and kinds["sh_lgs2"][1] == "LGS2"
    ho = c["loops"]["ho"]
    assert ho["law"] == "polc" and ho["controller"] == {"kind": "integrator", "gain": 0.3}
    # the filter's delay 1 + the DM's out_layer:-1 step: the plant z^-2 of SPECULA's loop
    assert ho["delay_frames"] == 2.0 and ho["rate_hz"] == pytest.approx(500.0)
    assert c["loops"]["lo"]["controller"]["gain"] == 0.4
    assert any("int0.3_50" in n for n in r.notes)
    # with LGS the single (ground) layer starts after tip-tilt and focus: those are the LO
    # loop's; the DM keeps them (the SCAO case keeps the DM's modes, test above)
    (dm,) = c["dms"]
    assert dm["first_mode"] == 2 and dm["n_modes"] == 50
    assert c["reconstruction"] == [
        {"distance_m": 0.0, "n_modes": 47, "first_mode": 5, "pitch_m": dm["pitch_m"]}
    ]
    parse_config(yaml.safe_dump(c))  # the result is a valid configuration


def test_overrides_remove_and_simulation_index():
    p = _scao()
    skipped: dict[str, str] = {}
    combine_params(
        p,
        {
            "main_override": {"zenithAngleInDeg": 45.0},
            "dm_override_0": {"nmodes": 30},
            "dm_override_1": {"nmodes": 99},
            "remove": ["rec"],
            "extra": {"class": "WaveGenerator", "constant": 1.0},
        },
        "calib.yml",
        skipped,
    )
    assert p["main"]["zenithAngleInDeg"] == 45.0 and p["dm"]["nmodes"] == 30
    assert "rec" not in p and "extra" in p
    assert skipped == {"calib.yml:dm_override_1": "applies to simulation index 1 only"}
    with pytest.raises(SpeculaImportError, match="ghost_override: overrides object 'ghost'"):
        combine_params(p, {"ghost_override": {"a": 1}}, "calib.yml", {})
    with pytest.raises(SpeculaImportError, match=r"remove\[nope\]: no object"):
        combine_params(p, {"remove": ["nope"]}, "calib.yml", {})


@pytest.mark.parametrize(
    "edit, path, message",
    [
        (lambda p: p["sh"].update({"class": "Shack"}), "sh.class", "unknown SPECULA class 'Shack'"),
        (
            lambda p: p["control"]["inputs"].update({"delta_comm": "nothere.out_modes"}),
            "control.inputs.delta_comm",
            "refers to object 'nothere'",
        ),
        (
            lambda p: p["sh"].update({"subap_wanted_fov": "3 arcsec"}),
            "sh.subap_wanted_fov",
            "expected a number, got '3 arcsec'",
        ),
        (lambda p: p["sh"].update({"wavelengthInNm": 3000}), "sh.wavelengthInNm", "no photometric"),
        (lambda p: p["main"].update({"pixel_pitch": -0.05}), "main.pixel_pitch", "positive"),
        (
            lambda p: p["ngs"].update({"polar_coordinates": [10]}),
            "ngs.polar_coordinates",
            "[arcsec",
        ),
        (lambda p: p["dm"].pop("nmodes"), "dm.nmodes", "missing"),
    ],
    ids=[
        "unknown-class",
        "missing-object",
        "not-a-number",
        "no-band",
        "negative",
        "polar",
        "nmodes",
    ],
)
def test_bad_input_names_the_yaml_path(edit, path, message):
    p = _scao()
    edit(p)
    with pytest.raises(SpeculaImportError) as exc:
        map_specula(p)
    assert str(exc.value).startswith(f"{path}: ") and message in str(exc.value)


def test_summary_folds_numbered_objects_without_losing_any():
    lines = summarize({f"det{i}.size": "noise" for i in range(1, 7)} | {"main.root_dir": "run"})
    assert lines == ["det{1-6}.size: noise", "main.root_dir: run"]


# ------------------------------------------------------ the MORFEO files of SPECULA 1.1.0


@pytest.mark.parametrize(
    "files",
    [
        ["params_morfeo_full.yml"],
        ["params_morfeo_focus_ref.yml", "override_morfeo_focus_ref_2gpus.yml"],
    ],
)
def test_morfeo_files_import_valid_with_a_short_explained_list(files):
    r = import_specula([DATA / f for f in files])
    cfg = parse_config(yaml.safe_dump(r.config, sort_keys=False))
    assert [w.kind for w in cfg.wfs].count("lgs") == 6
    assert {w.kind for w in cfg.wfs} == {"lgs", "lo", "ref"}
    raw = yaml.safe_load((DATA / files[0]).read_text())
    assert [d.n_modes for d in cfg.dms] == [raw[f"dm{i}"]["nmodes"] for i in (1, 2, 3)]
    assert [d.conjugation_m for d in cfg.dms] == [600, 6500, 17500]
    assert cfg.telescope.diameter_m == pytest.approx(480 * 0.0802)
    assert len(cfg.atmosphere.heights_m) == 35 and cfg.atmosphere.seeing_arcsec == 0.65
    assert cfg.lgs.radius_arcsec == 45.0 and cfg.loops.ho.law == "polc"
    assert cfg.loops.ho.controller.gain == 0.25
    # SPECULA's LinearCombination gives tip-tilt, focus (M4's first three modes) and the
    # plate scale (dm3's first three) to the LO loops: the LGS loop's reconstruction
    # layers (and the Ref modes, taken from them) start after them, at the DMs' last mode
    assert [d.first_mode for d in cfg.dms] == [2, 7, 4]
    assert [ly.first_mode for ly in cfg.reconstruction] == [5, 7, 7]
    assert [ly.first_mode + ly.n_modes for ly in cfg.reconstruction] == [
        d.first_mode + d.n_modes for d in cfg.dms
    ]
    assert [ly.distance_m for ly in cfg.reconstruction] == [600, 6500, 17500]
    lines = summarize(r.unmapped)
    assert len(lines) <= 30 and all(": " in ln for ln in lines)
    assert all(reason for reason in r.unmapped.values())


def test_morfeo_small_has_a_dangling_reference():
    # params_morfeo_small.yml combines 'iir_lift.out_comm' but defines no iir_lift:
    # SPECULA itself cannot build it either.
    with pytest.raises(
        SpeculaImportError, match=r"in_vectors_list\[2\]: refers to object 'iir_lift'"
    ):
        import_specula([DATA / "params_morfeo_small.yml"])


def _run(*args):
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=120)


def test_cli_writes_a_config_that_validates(tmp_path):
    out = tmp_path / "morfeo.yaml"
    r = _run("config", "import-specula", str(DATA / "params_morfeo_full.yml"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "not mapped" in r.stdout and "is valid" in r.stdout
    text = out.read_text()
    assert "# not mapped (path: reason):" in text and "main.{display_server,root_dir" in text
    cfg = load_config(out)
    assert math.isclose(cfg.wfs[0].fov_arcsec, 16.1)
    assert cfg.compute.dtype == "float32"  # SPECULA's default precision
    assert _run("config", "validate", str(out)).returncode == 0
    # the full-scale build plans (cache, memory, FLOPs) without computing anything; with
    # an explicit memory budget, so that the verdict does not follow the machine's free
    # memory (the largest stage needs ≈ 13 GiB in float32, more than a loaded machine has)
    budget = yaml.safe_load(text)
    budget.setdefault("compute", {})["memory_limit_gib"] = 64.0
    planned = tmp_path / "morfeo_budget.yaml"
    planned.write_text(yaml.safe_dump(budget, sort_keys=False))
    r = _run("build", "--dry-run", "--config", str(planned), "--store", str(tmp_path / "store"))
    assert r.returncode == 0, r.stderr
    assert "to build" in r.stdout and not (tmp_path / "store" / "products").exists()


def test_cli_precision_option(tmp_path):
    out = tmp_path / "double.yaml"
    full = str(DATA / "params_morfeo_full.yml")
    r = _run("config", "import-specula", full, "--out", str(out), "--precision", "0")
    assert r.returncode == 0, r.stderr
    assert load_config(out).compute.dtype == "float64"
    assert "compute.dtype: float64 (SPECULA's global precision 0" in out.read_text()
    bad = _run(
        "config", "import-specula", full, "--out", str(tmp_path / "x.yaml"), "--precision", "7"
    )
    assert bad.returncode == 2 and "--precision: 7 is not a SPECULA precision" in bad.stderr
    assert "Traceback" not in bad.stderr and not (tmp_path / "x.yaml").exists()


def test_cli_bad_input_exits_2_with_the_path(tmp_path):
    bad = tmp_path / "bad.yml"
    bad.write_text(SCAO.replace("class: 'SH'", "class: 'Shack'"))
    r = _run("config", "import-specula", str(bad), "--out", str(tmp_path / "x.yaml"))
    assert r.returncode == 2
    assert "sh.class: unknown SPECULA class 'Shack'" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "x.yaml").exists()


def test_reconstruction_layers_of_an_lgs_system():
    from morfeo_calib.config.specula_import import reconstruction_layers

    dms = [
        {"name": "dm3", "conjugation_m": 17500.0, "pitch_m": 1.4, "n_modes": 100, "first_mode": 4},
        {"name": "dm1", "conjugation_m": 600.0, "pitch_m": 0.5, "n_modes": 400, "first_mode": 2},
    ]
    # the lowest DM (whatever its place in the file) gives the layer from Noll 5, the others
    # from Noll 7; the last modes are the DMs' (103 and 401)
    layers = reconstruction_layers(dms, lgs_ho=True)
    assert [(ly["first_mode"], ly["n_modes"]) for ly in layers] == [(7, 97), (5, 397)]
    # without LGS the DMs' own modes
    assert [ly["first_mode"] for ly in reconstruction_layers(dms, lgs_ho=False)] == [4, 2]
    few = [{**dms[1], "n_modes": 3}]
    with pytest.raises(SpeculaImportError, match=r"dm1\.nmodes: 3 modes from Noll 2"):
        reconstruction_layers(few, lgs_ho=True)
