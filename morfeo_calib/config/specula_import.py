"""Import of a SPECULA parameter file (YAML with ``class:`` objects) as our configuration.

:func:`load_specula_params` reads the main file and the additional files the way
SPECULA's ``Simul.combine_params`` does (``<name>_override`` merges into an object,
``remove: [...]`` deletes objects, ``<key>_<n>`` applies only to simulation index ``n``:
index 0 is taken, the others are reported; YAML anchors and ``<<:`` merges are resolved
by the YAML reader). :func:`map_specula` is the pure mapping onto our configuration
document (a dict that :func:`~morfeo_calib.config.loader.parse_config` validates), and
returns every field it did not map with its YAML path and the reason, plus the
assumptions it made (``notes``): nothing is dropped silently.

What maps where (units converted once, here):

* ``SimulParams`` — ``pixel_pupil × pixel_pitch`` → ``telescope.diameter_m``,
  ``pixel_pupil`` → ``telescope.pupil_samples``, ``zenithAngleInDeg`` →
  ``atmosphere.zenith_angle_deg``, ``1/time_step`` → loop rates without a detector;
* the atmosphere object (``AtmoEvolution`` …) — ``L0``, ``heights`` (vertical, at zenith,
  as ours), ``Cn2``; its ``seeing``/``wind_speed``/``wind_direction`` inputs are followed
  to their ``WaveGenerator.constant``;
* ``Source`` objects seen by an ``SH`` — finite ``height``: the LGS asterism (one radius,
  position angles in SH order, sodium altitude, wavelength); infinite: natural guide
  stars, one per position, magnitudes per band from ``wavelengthInNm``;
* ``SH`` + its ``CCD`` — ``subap_on_diameter``, ``subap_wanted_fov``, ``sensor_pxscale``,
  ``subap_npx``, ``wavelengthInNm``, ``rotAnglePhInDeg`` (lenslet rotation, same sign), CCD
  ``dt`` → ``frame_rate_hz``, ``readout_level`` → ``read_noise_e``, ``quantum_eff`` →
  ``throughput``; the kind is ``lgs`` for an LGS source, ``ref`` when the SH or its
  source is named ``ref``, ``lo`` otherwise;
* ``DM`` — ``height`` → ``conjugation_m``, ``nmodes`` → ``n_modes``, ``start_mode`` →
  ``first_mode = start_mode + 2`` (SPECULA's modal bases start at tip), the actuator
  pitch from an inline ``IFunc`` (``npixels·pixel_pitch/n_act``) or from the tag of its
  influence functions (``<N>pix_<n>nacts``: ``N·pixel_pitch/n``; ``<N>p_<n>a``: the
  pitch of ``n`` actuators on a disc of ``N`` pixels);
* control — the filter fed by a POLC reconstructor (``ModalrecImplicitPolc`` /
  ``ModalrecExplicitPolc``) of LGS slopes is the HO loop (law ``polc``; a ``Modalrec``:
  ``integrator``), by a ``Modalrec`` of LO slopes the LO tip-tilt loop, the focus
  integrator (fed through a slicer) the LO focus controller, the one of Ref slopes the
  Ref loop; ``Integrator.int_gain`` (one gain: the largest), an ``IirFilter`` whose data
  tag is ``int<g>_…`` an integrator of gain ``g``; ``delay`` + 1 frame (the DM's
  ``:-1`` feedback lag; SPECULA's CCD adds none at ``dt = time_step``) →
  ``delay_frames``, the plant ``z^−delay_frames`` of our loop;
* reconstruction layers: SPECULA files describe none (they live in its ``recmat``):
  one layer per DM (its conjugation, modes and pitch) is used, and said in ``notes``;
  with LGS, from Noll 5 on the lowest and Noll 7 above (:func:`reconstruction_layers`:
  the LO, focus and plate-scale modes SPECULA's ``LinearCombination`` takes from the LO
  loops are neither reconstructed from the LGS nor Ref modes);
* precision: SPECULA's global precision is a run option (``specula --precision``, 0
  double, 1 single — the default), not a file field: ``precision`` (default 1) sets
  ``compute.dtype`` (float32 / float64), and said in ``notes``.

Bad input raises :class:`SpeculaImportError` (exit 2) naming the YAML path: an unknown
``class``, a reference to an object that is not there, a value that does not convert.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from morfeo_calib.config.validators import LGS_LAYER_FIRST_NOLL, lgs_layer_first_nolls
from morfeo_calib.errors import MorfeoError
from morfeo_calib.products.export_specula import SPECULA_DM_FEEDBACK_FRAMES

#: SPECULA 1.1.0's processing and data object classes (``specula/processing_objects``,
#: ``specula/data_objects``, ``specula/display``): a ``class`` outside is refused.
SPECULA_CLASSES = frozenset(
    """APPCoronagraph AVC AtmoEvolution AtmoEvolutionUpDown AtmoInfiniteEvolution
    AtmoInfiniteEvolutionUpDown AtmoPropagation AtmoRandomPhase BaseOperation BaseSlicer
    CCD CiaoCiaoSensor CiaoCiaoSlopec CloseGainOptimizer ConvolutionKernel CurWfsSlopec
    CurvatureSensor DM DataBuffer DataPlotter DataPrint DataSource DataStore Demodulator
    DisplayServer DistributedSH DoublePhaseDisplay DoubleRoofSlopec DynamicDarkCalibrator
    DynamicIirFilter DynamicIntegrator DynamicPyrPupdataCalibrator ElectricFieldCombinator
    ElectricFieldReflection ExtSourcePyramid ExtendedSource FocalPlaneFilter
    FourQuadrantCoronagraph GainOptimizer GaussianConvolutionKernel GreyFilter IFunc
    IFuncInv IdealDerivativeSensor IirFilter IirFilterData ImCalibrator ImShSynimGenerator
    InfinitePhaseScreen Integrator IntensitySum Intmat LaserLaunchTelescope Layer Lenslet
    Lift LinearCombination LowPassFilter LyotCoronagraph M2C MVM MirrorCommandsCombinator
    ModalAnalysis Modalrec ModalrecExplicitPolc ModalrecImplicitPolc ModalrecMultirate
    ModesDisplay ModulatedDoubleRoof ModulatedPyramid MultiImCalibrator MultiRecCalibrator
    MultirateComplementaryFilter OpticalGainEstimator PAPLCoronagraph PSF PhaseDisplay
    PhaseExtractor PhaseFlattening PhaseScreenCube PhaseUnwrapper Phasescreen PixelsDisplay
    PixelsPupDisplay PlotDisplay PlotVectorDisplay PolyChromSH PolyChromWFS PolyCromPyramid
    PowerLoss PsfCoronagraph PsfDisplay PupData Pupilstop PupilstopController
    PushPullGenerator PyrPupdataCalibrator PyrSlopec RandomGenerator RecCalibrator Recmat
    RoundToMultiple SH ScheduleGenerator ShSlopec ShSubapCalibrator SimulParams
    SlopecDisplay SnCalibrator SoftLimiter Source SpatioTempArray SpeculaInput SpotMonitor
    SprintPyr SprintShSynim SsrFilter SsrFilterData SubapData TerminalInput TimeHistory
    TimeHistoryGenerator VibrationGenerator VortexCoronagraph WaveGenerator
    WindowedIntegration ZernikeSensor ZwfsSlopec""".split()
)

_ATMO = (
    "AtmoEvolution",
    "AtmoInfiniteEvolution",
    "AtmoEvolutionUpDown",
    "AtmoInfiniteEvolutionUpDown",
    "AtmoRandomPhase",
)
_POLC = ("ModalrecImplicitPolc", "ModalrecExplicitPolc")
_FILTERS = ("Integrator", "IirFilter")

#: Why whole classes are not mapped (the reason reported with their path).
_CLASS_REASONS = {
    "AtmoPropagation": "propagation set-up of the simulator (our geometry is derived)",
    "Pupilstop": "SPECULA pupil file tag (our pupil: telescope.obstruction_ratio, spiders)",
    "LaserLaunchTelescope": "LGS spot model of the simulator (not a calibration input)",
    "ShSlopec": "slope computer calibration tags (our valid subapertures are derived)",
    "IFunc": "influence-function file of the simulator (ours: dms[].influence)",
    "M2C": "modal basis file of the simulator (ours are built by the modal_bases stage)",
    "PSF": "science PSF of the simulation",
    "DataStore": "simulation output",
    "BaseSlicer": "signal routing of the simulation",
    "LinearCombination": "signal routing of the simulation",
    "BaseOperation": "signal routing of the simulation",
    "PushPullGenerator": "SPECULA calibration procedure (this tool computes the matrices)",
    "ImCalibrator": "SPECULA calibration procedure (this tool computes the matrices)",
    "MultiImCalibrator": "SPECULA calibration procedure (this tool computes the matrices)",
    "RecCalibrator": "SPECULA calibration procedure (this tool computes the matrices)",
    "MultiRecCalibrator": "SPECULA calibration procedure (this tool computes the matrices)",
    "ShSubapCalibrator": "SPECULA calibration procedure (valid subapertures are derived)",
    "SnCalibrator": "SPECULA calibration procedure (slope null)",
    "Modalrec": "its recmat is a product of this tool (reconstructor / lo_reconstructor)",
    "ModalrecImplicitPolc": "its recmat/projmat/intmat are products of this tool",
    "ModalrecExplicitPolc": "its recmat/projmat/intmat are products of this tool",
    "ModalrecMultirate": "multirate look-up tables are products of this tool",
    "MultirateComplementaryFilter": "complementary filters are products of this tool",
    "Lift": "LIFT piston sensing is not modelled here",
}

_BANDS = (
    ("V", 500, 600),
    ("R", 600, 800),
    ("I", 800, 1000),
    ("J", 1100, 1400),
    ("H", 1450, 1850),
    ("K", 1950, 2450),
)
ARCSEC_PER_RAD = 180 * 3600 / math.pi


class SpeculaImportError(MorfeoError):
    """A SPECULA parameter file that cannot be read or mapped; names the YAML path."""

    def __init__(self, path: str, message: str, source: str | None = None):
        self.path = path
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{path}: {message}")


@dataclass
class ImportResult:
    """Our configuration document, the fields left out (path → reason) and assumptions."""

    config: dict
    unmapped: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------- reading files


def _read_yaml(path: Path) -> dict:
    """One SPECULA parameter file as SPECULA reads it (plain YAML, the last duplicate key
    wins), refused (exit 2, naming the file) when it is not readable UTF-8 text within
    the configuration loader's bounds (size, YAML nodes with aliases followed), not YAML,
    or not a mapping of objects (each a mapping with string keys)."""
    from morfeo_calib.config.loader import MAX_CONFIG_BYTES, MAX_YAML_NODES, _expanded_size

    try:
        with open(path, "rb") as fh:  # bounded: a huge file or a device is not read whole
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise SpeculaImportError(str(path), f"cannot read the file ({exc.strerror})") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise SpeculaImportError(str(path), f"larger than {MAX_CONFIG_BYTES} bytes: not YAML")
    if b"\0" in raw:
        raise SpeculaImportError(str(path), "a binary file (NUL bytes), not YAML text")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SpeculaImportError(
            str(path), f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})"
        ) from None
    try:
        size = _expanded_size(yaml.compose(text, Loader=yaml.SafeLoader))
        if size > MAX_YAML_NODES:
            raise SpeculaImportError(
                str(path), f"expands to {size:.3g} YAML nodes, more than {MAX_YAML_NODES}"
            )
        doc = yaml.safe_load(text)
    except RecursionError:
        raise SpeculaImportError(str(path), "nested too deeply") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        raise SpeculaImportError(str(path), f"invalid YAML{line}") from None
    if not isinstance(doc, dict):
        raise SpeculaImportError(
            str(path),
            f"a SPECULA parameter file is a mapping of objects, not {_kind(doc)}",
        )
    for name, obj in doc.items():
        if str(name) == "remove":
            continue  # an override file's list of objects to remove (combine_params)
        if not isinstance(obj, dict):
            raise SpeculaImportError(
                str(name), f"an object is a mapping of its parameters, not {_kind(obj)}", str(path)
            )
        bad = [k for k in obj if not isinstance(k, str)]
        if bad:
            raise SpeculaImportError(
                f"{name}.{bad[0]!r}", "a parameter name must be a string", str(path)
            )
        if "class" in obj and not isinstance(obj["class"], str):
            raise SpeculaImportError(
                f"{name}.class",
                f"expected a SPECULA class name, not {_kind(obj['class'])}",
                str(path),
            )
        for key in ("inputs", "outputs"):
            if obj.get(key) is not None and not isinstance(obj[key], dict | list):
                raise SpeculaImportError(
                    f"{name}.{key}",
                    f"expected a mapping or a list, not {_kind(obj[key])}",
                    str(path),
                )
    return doc


def _kind(value: Any) -> str:
    """``a list``, ``an integer (42)``, ``nothing (an empty file)``: what was found."""
    if value is None:
        return "nothing (an empty document)"
    names = {list: "a list", int: "an integer", float: "a number", str: "a string",
             bool: "a boolean"}  # fmt: skip
    text = repr(value)
    return f"{names.get(type(value), type(value).__name__)} ({text[:40]})"


def combine_params(
    params: dict, additional: Mapping, source: str, skipped: dict[str, str], simul_idx: int = 0
) -> None:
    """Merge ``additional`` into ``params`` as SPECULA's ``Simul.combine_params`` does."""
    for name, values in additional.items():
        m = re.match(r"^(.*)_(\d+)$", str(name))
        if m:
            if int(m.group(2)) != simul_idx:
                skipped[f"{source}:{name}"] = f"applies to simulation index {m.group(2)} only"
                continue
            name = m.group(1)
        if name == "remove":
            if not isinstance(values, list):
                raise SpeculaImportError(f"{name}", "'remove' takes a list of object names", source)
            for obj in values:
                if obj not in params:
                    raise SpeculaImportError(f"remove[{obj}]", "no object of that name", source)
                del params[obj]
        elif str(name).endswith("_override"):
            obj = str(name)[: -len("_override")]
            if obj not in params:
                raise SpeculaImportError(
                    f"{name}", f"overrides object {obj!r}, not defined", source
                )
            if not isinstance(values, dict):
                raise SpeculaImportError(f"{name}", "an override is a mapping", source)
            params[obj] = {**params[obj], **values}
        else:
            if name in params:
                raise SpeculaImportError(f"{name}", "object defined twice", source)
            params[name] = values


def load_specula_params(files: Sequence[str | Path]) -> tuple[dict, dict[str, str]]:
    """The combined SPECULA parameters of ``files`` (main first) and the skipped entries."""
    if not files:
        raise SpeculaImportError("<files>", "no SPECULA parameter file given")
    params = _read_yaml(Path(files[0]))
    skipped: dict[str, str] = {}
    for f in files[1:]:
        combine_params(params, _read_yaml(Path(f)), str(f), skipped)
    return params, skipped


# ---------------------------------------------------------------------- value helpers


def _num(obj: str, key: str, value: Any, *, positive: bool = False) -> float:
    if value is None:
        raise SpeculaImportError(f"{obj}.{key}", "missing (needed by the mapping)")
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SpeculaImportError(f"{obj}.{key}", f"expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise SpeculaImportError(f"{obj}.{key}", f"expected a finite number, got {value!r}")
    if positive and not x > 0:
        raise SpeculaImportError(f"{obj}.{key}", f"expected a positive number, got {value!r}")
    return x


def _nums(obj: str, key: str, value: Any) -> list[float]:
    if not isinstance(value, list | tuple):
        value = [value]
    return [_num(obj, f"{key}[{i}]", v) for i, v in enumerate(value)]


def _band(obj: str, wavelength_nm: float) -> str:
    if abs(wavelength_nm - 589) < 1:
        return "Na"
    for name, lo, hi in _BANDS:
        if lo <= wavelength_nm < hi:
            return name
    raise SpeculaImportError(
        f"{obj}.wavelengthInNm", f"{wavelength_nm:g} nm is in no photometric band V R I J H K"
    )


def _owner(ref: Any) -> str | None:
    """Object name of an input reference ``'obj.output[:-1]'`` (or ``'alias-obj.out'``)."""
    if not isinstance(ref, str) or "." not in ref:
        return None
    name = ref.split(".", 1)[0]
    return name.split("-", 1)[1] if "-" in name else name


def _refs(params: dict, name: str) -> list[tuple[str, str]]:
    """``(yaml_path, referenced object)`` of every input and ``*_ref`` of object ``name``."""
    obj = params[name]
    out = []
    for k, v in (obj.get("inputs") or {}).items():
        items = v if isinstance(v, list) else [v]
        for i, item in enumerate(items):
            o = _owner(item)
            if o is not None:
                out.append((f"{name}.inputs.{k}" + (f"[{i}]" if isinstance(v, list) else ""), o))
    for k, v in obj.items():
        if k.endswith("_ref") or k.endswith("_dict_ref"):
            items = v if isinstance(v, list) else [v]
            for i, item in enumerate(items):
                if isinstance(item, str):
                    out.append((f"{name}.{k}" + (f"[{i}]" if isinstance(v, list) else ""), item))
    return out


def _check_graph(params: dict) -> None:
    for name, obj in params.items():
        if not isinstance(obj, dict):
            raise SpeculaImportError(str(name), f"expected an object mapping, got {obj!r}")
        cls = obj.get("class")
        if cls is None:
            raise SpeculaImportError(f"{name}.class", "missing")
        if not isinstance(cls, str) or cls not in SPECULA_CLASSES:
            raise SpeculaImportError(f"{name}.class", f"unknown SPECULA class {cls!r}")
        for path, target in _refs(params, name):
            if target not in params:
                raise SpeculaImportError(path, f"refers to object {target!r}, which is not defined")


# --------------------------------------------------------------------------- mapping


class _Mapper:
    def __init__(self, params: dict):
        self.p = params
        # the signal routing (inputs, outputs) is read by the graph analysis
        self.used: dict[str, set[str]] = {n: {"class"} for n in params}
        self.routing = {"inputs", "outputs"}
        self.reasons: dict[str, str] = {}  # path -> reason, for keys read but not mapped
        self.notes: list[str] = []

    def of_class(self, *classes: str) -> list[str]:
        return [n for n, o in self.p.items() if o.get("class") in classes]

    def get(self, name: str, key: str, default: Any = None) -> Any:
        self.used[name].add(key)
        return self.p[name].get(key, default)

    def skip(self, name: str, key: str, reason: str) -> None:
        if key in self.p[name]:
            self.used[name].add(key)
            self.reasons[f"{name}.{key}"] = reason

    def consumers(self, name: str) -> list[str]:
        """Objects that take an input from ``name``."""
        out = []
        for other in self.p:
            for _, target in _refs(self.p, other):
                if target == name and other not in out:
                    out.append(other)
        return out

    def input_owner(self, name: str, key: str) -> str | None:
        v = (self.p[name].get("inputs") or {}).get(key)
        self.used[name].add("inputs")
        return _owner(v[0] if isinstance(v, list) and v else v)


def _constant(m: _Mapper, name: str | None, what: str) -> Any:
    if name is None:
        return None
    if m.p[name].get("class") != "WaveGenerator" or "constant" not in m.p[name]:
        raise SpeculaImportError(f"{name}", f"{what}: expected a WaveGenerator with 'constant'")
    return m.get(name, "constant")


def _main(m: _Mapper, cfg: dict) -> float:
    mains = m.of_class("SimulParams")
    if len(mains) != 1:
        raise SpeculaImportError("<root>", f"expected one SimulParams object, found {len(mains)}")
    n = mains[0]
    npix = _num(n, "pixel_pupil", m.get(n, "pixel_pupil"), positive=True)
    pitch = _num(n, "pixel_pitch", m.get(n, "pixel_pitch"), positive=True)
    cfg["telescope"] = {"diameter_m": npix * pitch, "pupil_samples": int(npix)}
    cfg["_pixel_pitch"] = pitch
    if "zenithAngleInDeg" in m.p[n]:
        cfg.setdefault("atmosphere", {})["zenith_angle_deg"] = _num(
            n, "zenithAngleInDeg", m.get(n, "zenithAngleInDeg")
        )
    dt = _num(n, "time_step", m.get(n, "time_step", 0.001), positive=True)
    for k in ("root_dir", "total_time", "display_server", "add_modulation"):
        m.skip(n, k, "simulation run-time setting")
    return dt


def _atmosphere(m: _Mapper, cfg: dict) -> None:
    atmos = m.of_class(*_ATMO)
    if len(atmos) != 1:
        raise SpeculaImportError("<root>", f"expected one atmosphere object, found {len(atmos)}")
    a = atmos[0]
    atm = cfg.setdefault("atmosphere", {})
    atm["outer_scale_m"] = _num(a, "L0", m.get(a, "L0", 25.0), positive=True)
    heights = _nums(a, "heights", m.get(a, "heights"))
    cn2 = _nums(a, "Cn2", m.get(a, "Cn2"))
    atm["heights_m"], atm["cn2_fractions"] = heights, cn2
    seeing = _constant(m, m.input_owner(a, "seeing"), f"{a}.inputs.seeing")
    if seeing is None:
        raise SpeculaImportError(f"{a}.inputs.seeing", "missing: the seeing is needed")
    atm["seeing_arcsec"] = _num(f"{m.input_owner(a, 'seeing')}", "constant", seeing, positive=True)
    for key, ours in (("wind_speed", "wind_speed_m_s"), ("wind_direction", "wind_direction_deg")):
        owner = m.input_owner(a, key)
        v = _constant(m, owner, f"{a}.inputs.{key}")
        if owner is None or v is None:
            raise SpeculaImportError(f"{a}.inputs.{key}", "missing")
        vals = _nums(owner, "constant", v)
        if len(vals) == 1 and len(heights) > 1:
            vals = vals * len(heights)
        atm[ours] = vals
    for k in ("fov", "pixel_phasescreens", "seed", "extra_delta_time", "fov_in_m"):
        m.skip(a, k, "phase-screen generation setting of the simulator")
    m.used[a].add("simul_params_ref")


@dataclass
class _Wfs:
    name: str
    source: str
    lgs: bool


def _sensors(m: _Mapper, cfg: dict, dt: float) -> list[_Wfs]:
    shs = m.of_class("SH", "DistributedSH")
    if not shs:
        raise SpeculaImportError("<root>", "no SH wavefront sensor")
    wfs, out = [], []
    lgs_src: list[str] = []  # source objects, in SH order
    ngs_src: dict[str, tuple[float, float, list[str]]] = {}
    for sh in shs:
        src = m.input_owner(sh, "in_ef")
        ef = (m.p[sh].get("inputs") or {}).get("in_ef")
        # 'prop.out_<source>_ef': the source is named in the propagation output
        mm = re.match(r"^[^.]+\.out_(.+)_ef$", str(ef))
        if not mm or mm.group(1) not in m.p or m.p[mm.group(1)].get("class") != "Source":
            raise SpeculaImportError(f"{sh}.inputs.in_ef", f"no Source object for {ef!r}")
        src = mm.group(1)
        height = m.p[src].get("height", math.inf)
        lgs = isinstance(height, int | float) and math.isfinite(float(height))
        if lgs:
            if src not in lgs_src:
                lgs_src.append(src)
            source = f"LGS{lgs_src.index(src) + 1}"
        else:
            source = _ngs_name(m, src, ngs_src)
        lam = _num(sh, "wavelengthInNm", m.get(sh, "wavelengthInNm"), positive=True)
        fov = _num(sh, "subap_wanted_fov", m.get(sh, "subap_wanted_fov"), positive=True)
        pxs = _num(sh, "sensor_pxscale", m.get(sh, "sensor_pxscale"), positive=True)
        npx = _num(sh, "subap_npx", m.get(sh, "subap_npx"), positive=True)
        w = {
            "name": sh,
            "kind": "lgs" if lgs else ("ref" if "ref" in (sh + src).lower() else "lo"),
            "source": source,
            "n_subap": int(
                _num(sh, "subap_on_diameter", m.get(sh, "subap_on_diameter"), positive=True)
            ),
            "fov_arcsec": fov,
            "pixels_per_subap": int(npx),
            "pixel_scale_arcsec": pxs,
            "wavelength_nm": lam,
            "band": _band(sh, lam),
            "frame_rate_hz": 1.0 / dt,
            "lenslet_rotation_deg": _num(sh, "rotAnglePhInDeg", m.get(sh, "rotAnglePhInDeg", 0.0)),
        }
        if fov > npx * pxs * (1 + 1e-9):
            m.notes.append(
                f'{sh}: subap_wanted_fov {fov:g}" exceeds subap_npx × sensor_pxscale '
                f'{npx * pxs:g}"; the field stop is taken as the pixel window'
            )
            w["fov_arcsec"] = npx * pxs
        for k in (
            "fov_ovs_coeff",
            "laser_launch_tel_ref",
            "xShiftPhInPixel",
            "yShiftPhInPixel",
            "set_fov_res_to_turbpxsc",
            "target_device_idx",
            "target_rank",
            "convolGaussSpotSize",
        ):
            m.skip(sh, k, "SH image-formation setting of the simulator")
        _detector(m, sh, w)
        wfs.append(w)
        out.append(_Wfs(sh, source, lgs))
    cfg["wfs"] = wfs
    _sources(m, cfg, lgs_src, ngs_src)
    return out


def _detector(m: _Mapper, sh: str, w: dict) -> None:
    ccds = [c for c in m.consumers(sh) if m.p[c].get("class") == "CCD"]
    if not ccds:
        return
    c = ccds[0]
    if "dt" in m.p[c]:
        w["frame_rate_hz"] = 1.0 / _num(c, "dt", m.get(c, "dt"), positive=True)
    if m.p[c].get("readout_noise", False):
        w["read_noise_e"] = _num(c, "readout_level", m.get(c, "readout_level", 0.0))
    else:
        m.skip(c, "readout_level", "readout_noise is off: read_noise_e = 0")
        w["read_noise_e"] = 0.0
    if "quantum_eff" in m.p[c]:
        w["throughput"] = min(1.0, _num(c, "quantum_eff", m.get(c, "quantum_eff"), positive=True))
    m.used[c].add("readout_noise")
    for k in (
        "size",
        "bandw",
        "photon_noise",
        "excess_noise",
        "excess_delta",
        "binning",
        "emccd_gain",
        "target_device_idx",
        "target_rank",
        "background_level",
        "background_noise",
        "darkcurrent_level",
        "darkcurrent_noise",
        "cic_level",
        "cic_noise",
        "charge_diffusion",
        "charge_diffusion_fwhm",
        "pixelGains",
        "photon_seed",
        "readout_seed",
        "excess_seed",
        "start_time",
    ):
        m.skip(c, k, "detector noise model of the simulator (ours: sensors.noise)")
    m.used[c].add("simul_params_ref")


def _ngs_name(m: _Mapper, src: str, ngs: dict) -> str:
    pc = m.p[src].get("polar_coordinates")
    r, pa = (
        _nums(src, "polar_coordinates", pc)[:2]
        if isinstance(pc, list) and len(pc) == 2
        else (None, None)
    )
    if r is None:
        raise SpeculaImportError(f"{src}.polar_coordinates", f"expected [arcsec, deg], got {pc!r}")
    for name, (rr, pp, _) in ngs.items():
        if abs(rr - r) < 1e-9 and abs(pp - pa) < 1e-9:
            ngs[name][2].append(src)
            return name
    name = f"NGS{len(ngs) + 1}"
    ngs[name] = (r, pa, [src])
    return name


def _sources(m: _Mapper, cfg: dict, lgs_src: list[str], ngs: dict) -> None:
    if lgs_src:
        radii, angles = [], []
        for s in lgs_src:
            pc = m.get(s, "polar_coordinates")
            if not isinstance(pc, list) or len(pc) != 2:
                raise SpeculaImportError(
                    f"{s}.polar_coordinates", f"expected [arcsec, deg], got {pc!r}"
                )
            r, pa = _nums(s, "polar_coordinates", pc)
            radii.append(r)
            angles.append(pa)
        if max(radii) - min(radii) > 1e-6 * max(radii):
            raise SpeculaImportError(
                f"{lgs_src[0]}.polar_coordinates",
                f"LGS radii {radii} differ: our asterism is one circle (lgs.radius_arcsec)",
            )
        s0 = lgs_src[0]
        cfg["lgs"] = {
            "radius_arcsec": radii[0],
            "position_angles_deg": angles,
            "sodium_altitude_m": _num(s0, "height", m.get(s0, "height"), positive=True),
            "wavelength_nm": _num(
                s0, "wavelengthInNm", m.get(s0, "wavelengthInNm", 589.0), positive=True
            ),
        }
        for s in lgs_src:
            m.used[s].update({"height", "wavelengthInNm"})
            m.skip(s, "magnitude", "LGS return flux is lgs.photons_per_m2_per_s here")
    out = []
    for name, (r, pa, srcs) in ngs.items():
        mags = {}
        for s in srcs:
            m.used[s].update({"polar_coordinates", "height"})
            lam = _num(s, "wavelengthInNm", m.get(s, "wavelengthInNm", 500.0), positive=True)
            if "magnitude" in m.p[s]:
                mags[_band(s, lam)] = _num(s, "magnitude", m.get(s, "magnitude"))
        out.append({"name": name, "radius_arcsec": r, "position_angle_deg": pa, "magnitudes": mags})
        if len(srcs) > 1:
            m.notes.append(f"{name}: one star seen by {', '.join(srcs)} (same position)")
    if out:
        cfg["ngs"] = out


_TAG_PIX_NACTS = re.compile(r"(\d+)pix_(\d+)nacts")
_TAG_P_A = re.compile(r"_(\d+)p_(\d+)a(?:_|$)")


def _dm_pitch(m: _Mapper, dm: str, pixel_pitch: float) -> float | None:
    ref = m.p[dm].get("ifunc_ref")
    if isinstance(ref, str) and ref in m.p:
        f = m.p[ref]
        if "n_act" in f and "npixels" in f:
            n_act = _num(ref, "n_act", f["n_act"], positive=True)
            npix = _num(ref, "npixels", f["npixels"], positive=True)
            m.used[ref].update({"n_act", "npixels"})
            return npix * pixel_pitch / n_act
        tag = f.get("tag", "")
    else:
        tag = m.p[dm].get("ifunc_object", "")
    tag = str(tag)
    mm = _TAG_PIX_NACTS.search(tag)
    if mm:
        return int(mm.group(1)) * pixel_pitch / int(mm.group(2))
    mm = _TAG_P_A.search(tag)
    if mm:
        diameter = int(mm.group(1)) * pixel_pitch
        return diameter * math.sqrt(math.pi / (4 * int(mm.group(2))))
    return None


def _dms(m: _Mapper, cfg: dict, pixel_pitch: float) -> None:
    out = []
    for i, dm in enumerate(m.of_class("DM")):
        pitch = _dm_pitch(m, dm, pixel_pitch)
        if pitch is None:
            raise SpeculaImportError(
                f"{dm}.ifunc_object",
                "cannot tell the actuator pitch (an inline IFunc with n_act and npixels, or a "
                "tag '<N>pix_<n>nacts' / '<N>p_<n>a' is needed)",
            )
        m.used[dm].update({"ifunc_ref", "ifunc_object"})
        d: dict[str, Any] = {
            "name": dm,
            "conjugation_m": _num(dm, "height", m.get(dm, "height", 0.0)),
            "pitch_m": round(pitch, 6),
            "n_modes": int(_num(dm, "nmodes", m.get(dm, "nmodes"), positive=True)),
            "first_mode": int(_num(dm, "start_mode", m.get(dm, "start_mode", 0))) + 2,
        }
        out.append(d)
        m.notes.append(
            f"dms[{i}] {dm}: pitch {pitch:.4f} m from its influence functions' description; "
            f"first_mode = start_mode + 2 (SPECULA bases start at tip)"
        )
        for k in (
            "m2c_ref",
            "m2c_object",
            "sign",
            "idx_modes",
            "stroke",
            "mask_object",
            "target_device_idx",
            "target_rank",
            "pupilstop_ref",
        ):
            m.skip(dm, k, "DM model file or sign of the simulator (ours: dms[].influence)")
        m.used[dm].add("simul_params_ref")
    if not out:
        raise SpeculaImportError("<root>", "no DM object")
    cfg["dms"] = out
    lgs_ho = any(w["kind"] == "lgs" for w in cfg.get("wfs", []))
    cfg["reconstruction"] = reconstruction_layers(out, lgs_ho)
    m.notes.append(
        "reconstruction: the SPECULA file describes no reconstruction layers (they live in its "
        "recmat); one layer per DM (conjugation, modes, pitch) is used"
        + (
            f", from Noll {LGS_LAYER_FIRST_NOLL[0]} on the lowest and Noll "
            f"{LGS_LAYER_FIRST_NOLL[1]} above (the same last mode): with LGS the HO loop has "
            "no authority on tip-tilt, focus and plate scale (SPECULA's LinearCombination "
            "overwrites them with the LO and focus loops), so neither the tomography nor the "
            "Ref loop reconstructs them"
            if lgs_ho
            else ""
        )
    )


def reconstruction_layers(dms: list[dict], lgs_ho: bool) -> list[dict]:
    """One reconstruction layer per imported DM (its conjugation, pitch and last mode).

    With LGS (``lgs_ho``) a layer starts at :data:`LGS_LAYER_FIRST_NOLL` when its DM
    starts lower, keeping the DM's last mode: the DM still carries tip-tilt, focus and
    plate scale, commanded by the LO loops, but the LGS loop's layers (and the Ref modes
    taken from them) do not. Without LGS (an NGS SCAO file) the DM's modes are used.
    """
    floor = lgs_layer_first_nolls(d["conjugation_m"] for d in dms) if lgs_ho else [2] * len(dms)
    layers = []
    for d, lowest_noll in zip(dms, floor, strict=True):
        first = max(d["first_mode"], 2, lowest_noll)
        last = d["first_mode"] + d["n_modes"] - 1
        if last < first:
            raise SpeculaImportError(
                f"{d['name']}.nmodes",
                f"{d['n_modes']} modes from Noll {d['first_mode']} leave no reconstruction "
                f"mode from Noll {first}",
            )
        layers.append(
            {
                "distance_m": d["conjugation_m"],
                "n_modes": last - first + 1,
                "first_mode": first,
                "pitch_m": d["pitch_m"],
            }
        )
    return layers


def _controller(m: _Mapper, f: str) -> dict | None:
    cls = m.p[f]["class"]
    m.used[f].update({"delay", "n_modes"})
    if cls == "Integrator":
        gains = _nums(f, "int_gain", m.get(f, "int_gain", [0.5]))
        g = max(gains)
        if len(set(gains)) > 1:
            m.notes.append(f"{f}: per-mode gains {gains}; the largest, {g:g}, is used")
        if g <= 0:
            return None
        ff = m.p[f].get("ff")
        leak = _num(f, "ff", ff[0] if isinstance(ff, list) else ff) if ff is not None else 1.0
        m.used[f].add("ff")
        return {"kind": "integrator", "gain": g, "leak": leak}
    tag = str(m.get(f, "iir_filter_data_object", ""))
    mm = re.match(r"^int(\d+(?:\.\d*)?)_", tag)
    if mm and float(mm.group(1)) > 0:
        m.notes.append(f"{f}: integrator of gain {mm.group(1)} read from its data tag {tag!r}")
        return {"kind": "integrator", "gain": float(mm.group(1))}
    m.reasons[f"{f}.iir_filter_data_object"] = "filter data file (gain not readable from the tag)"
    return None


def _loops(m: _Mapper, cfg: dict, sensors: list[_Wfs], dt: float) -> None:
    kind_of = {w["name"]: w["kind"] for w in cfg["wfs"]}
    rate_of = {w["name"]: w["frame_rate_hz"] for w in cfg["wfs"]}
    slopec_kind, slopec_wfs = {}, {}
    for sh in kind_of:
        for c in m.consumers(sh):
            for s in m.consumers(c) if m.p[c].get("class") == "CCD" else [c]:
                if m.p[s].get("class") in ("ShSlopec",):
                    slopec_kind[s], slopec_wfs[s] = kind_of[sh], sh
    loops: dict[str, Any] = {}
    for rec in m.of_class("Modalrec", *_POLC):
        feeds = [o for _, o in _refs(m.p, rec) if o in slopec_kind]
        kinds = {slopec_kind[o] for o in feeds}
        if len(kinds) != 1:
            continue
        kind = kinds.pop()
        # the filter fed by this reconstructor, directly, through one operation or slicer
        chain = m.consumers(rec)
        filters = [f for f in chain if m.p[f]["class"] in _FILTERS]
        via = [
            f
            for c in chain
            if m.p[c]["class"] not in _FILTERS
            for f in m.consumers(c)
            if m.p[f]["class"] in _FILTERS
        ]
        for f in filters + via:
            ctl = _controller(m, f)
            # SPECULA's loop delay: the filter's ``delay`` plus the DM's ``:-1`` feedback
            # step; its CCD with dt = time_step outputs the step it integrates (no more)
            delay = _num(f, "delay", m.p[f].get("delay", 0.0)) + SPECULA_DM_FEEDBACK_FRAMES
            rate = rate_of[slopec_wfs[feeds[0]]]
            if kind == "lgs":
                loops["ho"] = {
                    "rate_hz": rate,
                    "delay_frames": delay,
                    "law": "polc" if m.p[rec]["class"] in _POLC else "integrator",
                }
                if ctl:
                    loops["ho"]["controller"] = ctl
            elif kind == "lo":
                loops.setdefault("lo", {}).update({"rate_hz": rate, "delay_frames": delay})
                if ctl:
                    loops["lo"]["controller"] = {**ctl, "kind": "integrator"}
            elif f in via and ctl:  # the focus integrator behind a slicer of a Ref reconstructor
                loops.setdefault("lo", {})["focus_controller"] = ctl
            else:
                loops["ref"] = {"rate_hz": rate, "delay_frames": delay}
                if ctl:
                    loops["ref"]["controller"] = ctl
    defaults: dict[str, dict[str, Any]] = {
        "ho": {"controller": {"kind": "integrator", "gain": 0.25}},
        "lo": {
            "controller": {"kind": "integrator", "gain": 0.4},
            "focus_controller": {"kind": "integrator", "gain": 0.3},
            "rate_hz": 1.0 / dt,
            "delay_frames": 2.0,
        },
        "ref": {
            "controller": {"kind": "integrator", "gain": 6e-4},
            "rate_hz": 1.0 / dt,
            "delay_frames": 2.0,
        },
    }
    for name, loop in loops.items():
        for k, v in defaults[name].items():
            if k not in loop:
                loop[k] = v
                m.notes.append(f"loops.{name}.{k}: not in the SPECULA file, default {v}")
    if loops:
        loops["allow_sensitivity_violation"] = True
        m.notes.append(
            "loops.allow_sensitivity_violation: true (SPECULA's gains are taken as they are; "
            "`control analyze` checks the margins)"
        )
        cfg["loops"] = loops


#: SPECULA's run option ``--precision`` (``specula.init``): 0 double, 1 single. It is not
#: in the parameter files; ``specula`` (the command) runs with 1 unless told otherwise.
SPECULA_DEFAULT_PRECISION = 1
_PRECISION_DTYPE = {0: "float64", 1: "float32"}


def _compute(m: _Mapper, cfg: dict, precision: int) -> None:
    """``compute.dtype`` from SPECULA's global precision (a run option, not a file field)."""
    if precision not in _PRECISION_DTYPE:
        raise SpeculaImportError(
            "--precision", f"{precision!r} is not a SPECULA precision (0: double, 1: single)"
        )
    dtype = _PRECISION_DTYPE[precision]
    cfg["compute"] = {"dtype": dtype}
    m.notes.append(
        f"compute.dtype: {dtype} (SPECULA's global precision {precision}, its run option "
        f"--precision: not in the parameter files; specula runs single precision unless "
        f"told otherwise)"
    )


def map_specula(
    params: dict,
    *,
    name: str = "specula",
    skipped: Mapping[str, str] | None = None,
    precision: int = SPECULA_DEFAULT_PRECISION,
) -> ImportResult:
    """Our configuration document from combined SPECULA ``params`` (pure; see module doc).

    ``precision`` is SPECULA's global precision (0: double, 1: single — its run option
    ``--precision``, default 1), which sets ``compute.dtype``.
    """
    _check_graph(params)
    m = _Mapper(params)
    cfg: dict = {"name": name, "description": "imported from a SPECULA parameter file"}
    dt = _main(m, cfg)
    _atmosphere(m, cfg)
    sensors = _sensors(m, cfg, dt)
    pixel_pitch = cfg.pop("_pixel_pitch")
    _dms(m, cfg, pixel_pitch)
    _loops(m, cfg, sensors, dt)
    technical = 2 * max(
        [w["radius_arcsec"] for w in cfg.get("ngs", [])]
        + [cfg.get("lgs", {}).get("radius_arcsec", 0)]
    )
    cfg["telescope"]["technical_fov_arcsec"] = max(160.0, math.ceil(technical + 10))
    m.notes.append(
        f"telescope.technical_fov_arcsec: {cfg['telescope']['technical_fov_arcsec']:g} (MORFEO's "
        '160, or the guide-star field + 10"); polar_coordinates angles taken as our position '
        "angles (x = array axis 1, towards y)"
    )
    _compute(m, cfg, precision)
    unmapped = dict(skipped or {})
    for obj, keys in m.used.items():
        cls = params[obj].get("class")
        untouched = [k for k in params[obj] if k not in keys | m.routing]
        if cls == "Source" and keys == {"class"}:
            unmapped[obj] = "Source: seen by no SH (a science direction: projection.field here)"
            continue
        if keys == {"class"} or cls in _CLASS_REASONS and keys <= {"class", "inputs"}:
            unmapped[obj] = f"{cls}: " + _CLASS_REASONS.get(cls, "not used by the calibration")
            continue
        for k in untouched:
            unmapped[f"{obj}.{k}"] = f"{cls}.{k}: not used by the calibration"
    for path, reason in m.reasons.items():
        if reason:
            unmapped[path] = reason
    return ImportResult(cfg, dict(sorted(unmapped.items())), m.notes)


def summarize(unmapped: Mapping[str, str]) -> list[str]:
    """Every unmapped path, one line per reason, numbered objects folded.

    ``detector_lgs1.size`` … ``detector_lgs6.bandw`` become
    ``detector_lgs{1-6}.{bandw,size}``; nothing is left out.
    """
    by_reason: dict[str, dict[tuple[str, str], set[str]]] = {}
    for path, reason in unmapped.items():
        obj, _, key = path.partition(".")
        mm = re.match(r"^(.*?)(\d+)$", obj)
        stem, idx = (mm.group(1), mm.group(2)) if mm else (obj, "")
        by_reason.setdefault(reason, {}).setdefault((stem, key), set()).add(idx)
    lines = []
    for reason in sorted(by_reason):
        groups: dict[tuple[str, tuple[str, ...]], list[str]] = {}
        for (stem, key), idx in by_reason[reason].items():
            groups.setdefault((stem, tuple(sorted(idx, key=lambda i: (len(i), i)))), []).append(key)
        parts = []
        for (stem, idx), keys in sorted(groups.items()):
            name = stem + _fold(idx)
            keys = sorted(k for k in keys if k)
            parts.append(
                name
                + (
                    ""
                    if not keys
                    else "." + (keys[0] if len(keys) == 1 else "{" + ",".join(keys) + "}")
                )
            )
        lines.append(f"{', '.join(parts)}: {reason}")
    return lines


def _fold(idx: tuple[str, ...]) -> str:
    if idx == ("",):
        return ""
    nums = [int(i) for i in idx if i]
    if len(nums) > 2 and nums == list(range(nums[0], nums[0] + len(nums))):
        return "{" + f"{nums[0]}-{nums[-1]}" + "}"
    return "{" + ",".join(idx) + "}" if len(idx) > 1 else idx[0]


def import_specula(
    files: Sequence[str | Path],
    *,
    name: str | None = None,
    precision: int = SPECULA_DEFAULT_PRECISION,
) -> ImportResult:
    """Read and combine SPECULA parameter ``files`` and map them (:func:`map_specula`)."""
    params, skipped = load_specula_params(files)
    return map_specula(
        params, name=name or Path(files[0]).stem, skipped=skipped, precision=precision
    )
