"""Issue 30: a misuse sweep of every command of the CLI.

Every command and sub-command of the typer application is found by introspection (a new
command is swept as soon as it exists: :func:`test_every_command_has_a_baseline` fails
until it has a valid baseline invocation here). For each of its parameters, classified
by type (path, float, int, str) and by role (input file, output file, output directory,
product store, elevation, signed angle, ...), a family of bad values replaces the
parameter's value in the baseline. Each case must end with an exit code of README's
table (2 usage/config, 3 integrity, 5 OS refused; 1 only for a validation that ran),
exactly one line starting with ``error:``, that line (or the problem lines under it)
naming the parameter or the value, no traceback, and the product store untouched.

The cases are meant to fail before any heavy work (a bad value is refused at parse or
check time), so the sweep of several hundred cases takes a few minutes; a case that
goes on to compute is itself a defect (a bad value accepted).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from morfeo_calib.cli.app import app
from tests.conftest import MINI, ROOT

SPECULA = ROOT / "tests" / "data" / "specula"
NIGHT = "2026-12-17"
TIME = "2026-12-18T03:00:00"

# ------------------------------------------------------------------------ introspection


def commands(group=None, path=()) -> list[tuple[tuple[str, ...], object]]:
    """``(command path, click command)`` of every leaf command of the application."""
    group = typer.main.get_command(app) if group is None else group
    out = []
    for name, cmd in sorted(getattr(group, "commands", {}).items()):
        if getattr(cmd, "commands", None) is not None and hasattr(cmd, "list_commands"):
            out += commands(cmd, path + (name,))
        else:
            out.append((path + (name,), cmd))
    return out


def _annotation(param) -> object:
    desc = getattr(param, "type_descriptor", None)
    return desc.annotation if desc is not None else getattr(param, "type", None)


def kind_of(param) -> str:
    """``path``, ``float``, ``int``, ``str``, ``float2`` (a pair of numbers), ``sky2`` (a
    pair of sky coordinates: degrees or sexagesimal) or ``flag``."""
    if getattr(param, "is_flag", False):
        return "flag"
    ann = _annotation(param)
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin is list:
        ann = args[0]
    elif origin is tuple:
        if args == (float, float):
            return "float2"
        return "sky2" if args == (str, str) else "tuple"
    elif args:  # Optional[...]
        ann = next(a for a in args if a is not type(None))
    return {Path: "path", float: "float", int: "int", str: "str", bool: "flag"}.get(ann, "?")


def pname(param) -> str:
    """The name a parameter is known by: its first long option, else the argument name."""
    longs = [o for o in param.opts if o.startswith("--")]
    return longs[0] if longs else param.name


# ---------------------------------------------------------------------- the baselines

#: A valid invocation of every command: parameter → tokens; ``{NAME}`` placeholders are
#: filled from the module's fixtures. Commands that write into ``--store`` are WRITERS.
BASELINES: dict[tuple[str, ...], dict[str, list[str]]] = {
    ("build",): {"stages": ["ncpa_lut"], "--config": ["{MINI}"], "--store": ["{STORE}"]},
    ("run",): {"--config": ["{MINI}"], "--store": ["{STORE}"]},
    ("validate",): {"--config": ["{MINI}"], "--store": ["{STORE}"]},
    ("config", "validate"): {"file": ["{MINI}"]},
    ("config", "show"): {"file": ["{MINI}"]},
    ("config", "schema"): {"--out": ["{TMP}/schemas"]},
    ("config", "import-specula"): {
        "files": [
            "{SPECULA}/params_morfeo_focus_ref.yml",
            "{SPECULA}/override_morfeo_focus_ref_2gpus.yml",
        ],
        "--out": ["{TMP}/imported.yaml"],
    },  # fmt: skip
    ("control", "analyze"): {"--config": ["{MINI}"]},
    ("store", "list"): {"--store": ["{STORE}"]},
    ("store", "inspect"): {"path_or_key": ["{KEY}"], "--store": ["{STORE}"]},
    ("store", "verify"): {"--store": ["{STORE}"]},
    ("store", "diff"): {"a": ["{KEY}"], "b": ["{KEY}"], "--store": ["{STORE}"]},
    ("store", "export"): {
        "keys": ["{EXPORT_KEY}"],
        "--out": ["{TMP}/export"],
        "--store": ["{STORE}"],
    },
    ("misreg", "estimate"): {
        "--config": ["{MINI}"],
        "--store": ["{STORE}"],
        "--measured": ["{MEASURED}"],
    },
    ("pupil", "estimate"): {
        "--config": ["{MINI}"],
        "--store": ["{STORE}"],
        "--measured": ["{FLUX}"],
    },
    ("ncpa", "preset"): {
        "--config": ["{MINI}"],
        "--store": ["{STORE}"],
        "--elevation": ["57"],
        "--derotation": ["100"],
        "--sodium-altitude": ["92000"],
    },
    ("ncpa", "update"): {
        "--config": ["{MINI}"],
        "--store": ["{STORE}"],
        "--telemetry": ["{TELEMETRY}"],
    },
    ("ncpa", "ref-gain"): {
        "--config": ["{MINI}"],
        "--store": ["{STORE}"],
        "--r-mag": ["16"],
        "--rate": ["100"],
    },
    ("schedule", "plan"): {
        "--config": ["{MINI}"],
        "--target": ["60", "-30"],
        "--night": [NIGHT],
        "--store": ["{STORE}"],
    },
    ("schedule", "next"): {
        "--config": ["{MINI}"],
        "--target": ["60", "-30"],
        "--time": [TIME],
        "--store": ["{STORE}"],
    },
    ("schedule", "build"): {
        "--config": ["{MINI}"],
        "--target": ["60", "-30"],
        "--night": [NIGHT],
        "--store": ["{STORE}"],
    },
}
WRITERS = {
    ("build",),
    ("run",),
    ("misreg", "estimate"),
    ("pupil", "estimate"),
    ("ncpa", "preset"),
    ("ncpa", "update"),
    ("schedule", "build"),
}
#: Writers that create a store that does not exist yet (a missing store is valid there).
CREATE_STORE = {
    ("build",),
    ("run",),
    ("misreg", "estimate"),
    ("pupil", "estimate"),
    ("schedule", "build"),
}

# ----------------------------------------------------------------------- the roles

#: Path parameters that name a file the command writes (every other path is read).
OUTPUT_FILES = {"--png", "--report", "--json", "--save-measured", "--out"}
#: ... or a directory it writes into.
OUTPUT_DIRS = {(("store", "export"), "--out"), (("config", "schema"), "--out")}
#: Output files with a fixed format, by extension.
EXTENSIONS = {"--png": ".png"}
#: Float parameters for which any finite value in a range holds a negative one.
SIGNED = {"--derotation", "--asterism-rotation"}
ELEVATIONS = {"--elevation"}
#: Integer parameters that must be at least 1 (the others at least 0).
AT_LEAST_ONE = {"--steps", "--frames", "--repeats", "--workers"}
#: Bad values of string parameters (a string parameter missing here gets GENERIC_STR).
BAD_STR = {
    "stages": ["no_such_stage"],
    "--elevations": ["nan:80:1", "30:80:0", "a:b:c", "80:30:-5"],
    "--cluster": ["no-such-cluster"],
    "--night": ["2026-13-45", "yesterday"],
    "--start": ["not-a-time"],
    "--end": ["not-a-time"],
    "--time": ["not-a-time", "2026-02-30T00:00:00"],
    "--lut": ["ffffffffffff"],
    "--format": ["fits"],
    "--n-modes": ["ho=0", "ho", "=3"],
    "--wfs": ["NO_SUCH_WFS"],
    "--dm": ["NO_SUCH_DM"],
    "--product": ["no_such_type"],
    "keys": ["ffffffffffff"],
    "path_or_key": ["ffffffffffff"],
    "a": ["ffffffffffff"],
    "b": ["ffffffffffff"],
    "--name": ["a\x00b", "two\nlines", " "],
}
GENERIC_STR = ["\x01no such thing"]
#: Parameters not swept, and why.
NOT_SWEPT = {
    "--scheduler": "an address: a bad one makes dask wait for its connection timeout",
}
#: (command, parameter, value kind) cases where the "bad" value is a valid input.
VALID = {
    (("store", "list"), "--product", "no_such_type"),  # lists nothing
    (("store", "list"), "--store", "empty_dir"),  # an empty store: nothing to list
    (("store", "verify"), "--store", "empty_dir"),  # ... nothing to verify
    (("schedule", "plan"), "--store", "missing"),  # the timeline says what is missing
    (("schedule", "plan"), "--store", "empty_dir"),
    (("schedule", "next"), "--store", "missing"),
    (("schedule", "next"), "--store", "empty_dir"),
}

FILE_KINDS = (
    "missing",
    "directory",
    "empty",
    "binary",
    "latin1",
    "yaml_list",
    "yaml_int",
    "binary_h5",
    "binary_fits",
    "truncated_h5",
    "truncated_fits",
)
OUT_FILE_KINDS = ("directory", "readonly", "under_a_file")
OUT_DIR_KINDS = ("a_file", "readonly")
STORE_KINDS = ("a_file", "missing", "empty_dir", "readonly")
NONFINITE = ("nan", "inf", "-inf", "1e308", "-1e308")


@dataclass(frozen=True)
class Case:
    command: tuple[str, ...]
    param: str
    kind: str  # the family: file, out_file, out_dir, store, value
    value: str  # the bad value (or its symbolic name for paths)
    codes: tuple[int, ...]
    slot: int | None = None  # which value of a pair (``--target``)

    @property
    def id(self) -> str:
        v = self.value.encode("unicode_escape").decode() or "empty"
        slot = "" if self.slot is None else f"[{self.slot}]"
        return f"{' '.join(self.command)}:{self.param}{slot}={v}"


def _cases_for(path: tuple[str, ...], param) -> list[Case]:
    name, kind = pname(param), kind_of(param)
    if name in NOT_SWEPT or kind == "flag":
        return []
    out = []
    if kind == "path" and name == "--store":
        for k in STORE_KINDS:
            if k == "readonly" and path not in WRITERS:
                continue  # reading a read-only store is valid
            if k in ("missing", "empty_dir") and path in CREATE_STORE:
                continue  # a new store
            codes = (5,) if k == "readonly" else (2, 3)
            out.append(Case(path, name, "store", k, codes))
    elif kind == "path" and (path, name) in OUTPUT_DIRS:
        out += [Case(path, name, "out_dir", k, (5,) if k == "readonly" else (2, 5))
                for k in OUT_DIR_KINDS]  # fmt: skip
    elif kind == "path" and name in OUTPUT_FILES:
        out += [Case(path, name, "out_file", k, (5,) if k == "readonly" else (2, 5))
                for k in OUT_FILE_KINDS]  # fmt: skip
        if name in EXTENSIONS:
            out.append(Case(path, name, "out_file", "bad_extension", (2,)))
    elif kind == "path" or name in ("path_or_key", "a", "b"):
        out += [Case(path, name, "file", k, (2, 3)) for k in FILE_KINDS]
        if kind == "str":
            out += [Case(path, name, "value", v, (2, 3)) for v in BAD_STR.get(name, ())]
    elif kind == "float":
        bad = list(NONFINITE)
        if name not in SIGNED:
            bad.append("-50")
        if name in ELEVATIONS:
            bad += ["0", "91.5"]
        out += [Case(path, name, "value", v, (2,)) for v in bad]
    elif kind == "float2":  # --target RA DEC
        for slot in (0, 1):
            bad = list(NONFINITE) + (["-50", "360"] if slot == 0 else ["-90.5", "91"])
            out += [Case(path, name, "value", v, (2,), slot) for v in bad]
    elif kind == "sky2":  # --target RA DEC: decimal degrees or sexagesimal
        for slot in (0, 1):
            bad = list(NONFINITE) + ["abc", ""]
            bad += (
                ["-50", "360", "24:00:00", "10:61:00"]
                if slot == 0
                else ["-90.5", "91", "-90:00:01"]
            )
            out += [Case(path, name, "value", v, (2,), slot) for v in bad]
    elif kind == "int":
        bad = ["-1", "1.5", "nan", str(10**30)] + (["0"] if name in AT_LEAST_ONE else [])
        if name == "--precision":
            bad.append("2")
        out += [Case(path, name, "value", v, (2,)) for v in bad]
    elif kind == "str":
        out += [Case(path, name, "value", v, (2, 3)) for v in BAD_STR.get(name, GENERIC_STR)]
    else:
        raise AssertionError(f"{' '.join(path)} {name}: parameter type {kind} not swept")
    return [c for c in out if (c.command, c.param, c.value) not in VALID]


def all_cases() -> list[Case]:
    return [c for path, cmd in commands() for p in cmd.params for c in _cases_for(path, p)]


CASES = all_cases()


def test_every_command_has_a_baseline():
    """A new command is swept once it has a valid baseline (and is a writer or not)."""
    missing = [" ".join(p) for p, _ in commands() if p not in BASELINES]
    assert not missing, f"add a baseline invocation for: {missing}"
    assert len(CASES) > 300


def test_every_swept_parameter_is_known():
    """Every parameter of every command is swept or excluded with a reason."""
    for path, cmd in commands():
        for p in cmd.params:
            assert kind_of(p) != "?", (path, p.name)


# ------------------------------------------------------------------------- fixtures


@contextlib.contextmanager
def _read_only(directory: Path):
    """``directory`` made read-only for the duration (a read-only bind mount as root)."""
    if os.geteuid() == 0:
        a = subprocess.run(["mount", "--bind", str(directory), str(directory)],
                           capture_output=True)  # fmt: skip
        b = a.returncode == 0 and subprocess.run(
            ["mount", "-o", "remount,ro,bind", str(directory)], capture_output=True
        )
        if not (b and b.returncode == 0):
            if a.returncode == 0:
                subprocess.run(["umount", str(directory)], capture_output=True)
            yield None
            return
        try:
            yield directory
        finally:
            subprocess.run(["umount", str(directory)], capture_output=True)
    else:
        for p in [directory, *directory.rglob("*")]:
            p.chmod(0o555 if p.is_dir() else 0o444)
        try:
            yield directory
        finally:
            for p in [directory, *directory.rglob("*")]:
                p.chmod(0o755 if p.is_dir() else 0o644)


def _bad_files(d: Path) -> dict[str, Path]:
    import h5py
    from astropy.io import fits

    d.mkdir()
    files = {"missing": d / "missing.yaml", "directory": d / "a_directory"}
    files["directory"].mkdir()
    contents = {
        "empty": ("empty.yaml", b""),
        "binary": ("binary.yaml", bytes(range(256)) * 8),
        "latin1": ("latin1.yaml", "name: caf\xe9\ndescription: \xb5\n".encode("latin-1")),
        "yaml_list": ("list.yaml", b"- a\n- b\n"),
        "yaml_int": ("int.yaml", b"42\n"),
        "binary_h5": ("binary.h5", bytes(range(256)) * 8),
        "binary_fits": ("binary.fits", bytes(range(256)) * 8),
    }
    for kind, (fname, data) in contents.items():
        files[kind] = d / fname
        files[kind].write_bytes(data)
    h5 = d / "full.h5"
    with h5py.File(h5, "w") as f:
        f.attrs["format"] = "x"
        f.create_dataset("a", data=np.arange(10000.0))
    files["truncated_h5"] = d / "truncated.h5"
    files["truncated_h5"].write_bytes(h5.read_bytes()[: h5.stat().st_size // 2])
    ff = d / "full.fits"
    fits.HDUList([fits.PrimaryHDU(np.arange(10000.0))]).writeto(ff)
    files["truncated_fits"] = d / "truncated.fits"
    files["truncated_fits"].write_bytes(ff.read_bytes()[: ff.stat().st_size // 2])
    return files


def _measured(path: Path) -> Path:
    from morfeo_calib.config import load_config
    from morfeo_calib.misregistration.campaign import measure_from_runner
    from morfeo_calib.misregistration.measured_io import write_measured

    cfg = load_config(MINI)
    meas = measure_from_runner(cfg, 30.0, seed=0, noise=False, repeats=1, amplitude_m=500e-9,
                               wfs_names=["LGSWFS1"], dm_names=["M4"])  # fmt: skip
    write_measured(path, meas)
    return path


def _flux(path: Path) -> Path:
    from morfeo_calib.cli.pupil_cmd import runner_flux_maps
    from morfeo_calib.config import load_config
    from morfeo_calib.pupil.flux_io import write_flux

    maps = runner_flux_maps(load_config(MINI), ["LGSWFS1"], seed=0, noise=True, frames=20)
    write_flux(path, maps)
    return path


def _telemetry(store: Path, path: Path) -> Path:
    from morfeo_calib.ncpa.lut import NCPALut
    from morfeo_calib.ncpa.telemetry import Observation, write_telemetry
    from morfeo_calib.products.store import Store

    (e,) = Store(store).entries("ncpa_lut")
    lut = NCPALut.from_product(Store(store).read(e.key))
    n = 20
    node = lut.axes.nodes()[2, 4, 2]
    c = np.repeat(lut.coefficients[2, 4, 2][None], n, axis=0)
    obs = Observation("obs", np.arange(n, dtype=float), c @ lut.modal_images.T,
                      np.full(n, node[0]), np.full(n, node[1]), np.full(n, node[2]),
                      np.ones(n, bool), lut.dm_modes)  # fmt: skip
    write_telemetry(path, obs)
    return path


@pytest.fixture(scope="module")
def sweep(gate_store, tmp_path_factory):
    """The baseline inputs: a copy of the session's gate store with the NCPA and Ref gain
    tables added, measured matrices, flux maps, telemetry, bad files, and a read-only
    copy of the store."""
    from morfeo_calib.config import load_config
    from morfeo_calib.pipeline.build import plan, run_plan
    from morfeo_calib.pipeline.executors import make_executor
    from morfeo_calib.pipeline.registry import default_graph
    from morfeo_calib.products.store import Store

    d = tmp_path_factory.mktemp("sweep")
    store = Store(shutil.copytree(gate_store.root, d / "store"))
    cfg = load_config(MINI)
    items = plan(cfg, default_graph(), store, ["ncpa_lut", "ref_gain_lut"], [{}])
    run_plan(cfg, items, store, make_executor(workers=1))
    keys = {e.product: e.key for e in store.entries()}
    values = {
        "MINI": str(MINI),
        "SPECULA": str(SPECULA),
        "STORE": str(store.root),
        "KEY": keys["ncpa_lut"],
        "EXPORT_KEY": keys["command_matrix"],
        "MEASURED": str(_measured(d / "measured.h5")),
        "FLUX": str(_flux(d / "flux.h5")),
        "TELEMETRY": str(_telemetry(store.root, d / "telemetry.h5")),
    }
    files = _bad_files(d / "bad")
    (d / "a_file").write_text("not a directory\n")
    (d / "empty_dir").mkdir()
    ro = d / "ro"
    shutil.copytree(store.root, ro / "store")
    with _read_only(ro) as ro_dir:
        yield {"values": values, "files": files, "dir": d, "ro": ro_dir}


def _snapshot(root: Path) -> dict[str, tuple[int, int, str]]:
    """Every file of ``root``: (size, mtime, sha256 of the catalog and small files)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != ".lock":
            st = p.stat()
            digest = hashlib.sha256(p.read_bytes()).hexdigest() if st.st_size < 1 << 16 else ""
            out[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns, digest)
    return out


def _bad_tokens(case: Case, sweep: dict, tmp: Path) -> list[str]:
    """The tokens of the bad value (paths made real under ``tmp`` or the fixtures)."""
    d = sweep["dir"]
    if case.kind == "file":
        return [str(sweep["files"][case.value])]
    if case.kind == "store":
        if case.value == "readonly":
            if sweep["ro"] is None:
                pytest.skip("no read-only directory available")
            return [str(sweep["ro"] / "store")]
        return [str({"a_file": d / "a_file", "missing": tmp / "no_store",
                     "empty_dir": d / "empty_dir"}[case.value])]  # fmt: skip
    if case.kind in ("out_file", "out_dir"):
        ext = EXTENSIONS.get(case.param, "") if case.kind == "out_file" else ""
        if case.value == "readonly":
            if sweep["ro"] is None:
                pytest.skip("no read-only directory available")
            return [str(sweep["ro"] / f"out{ext}")]
        if case.value == "directory":
            (tmp / f"a_directory{ext}").mkdir()
            return [str(tmp / f"a_directory{ext}")]
        if case.value == "a_file":
            return [str(d / "a_file")]
        if case.value == "under_a_file":
            return [str(d / "a_file" / f"out{ext}")]
        if case.value == "bad_extension":
            return [str(tmp / "plot.xyz")]
    return [case.value]


def _argv(case: Case, sweep: dict, tmp: Path) -> tuple[list[str], str]:
    """The baseline's argv with the case's bad value in place, and that value."""
    base = {k: list(v) for k, v in BASELINES[case.command].items()}
    values = {**sweep["values"], "TMP": str(tmp)}
    bad = _bad_tokens(case, sweep, tmp)
    value = bad[0]
    if case.slot is not None:
        bad = [*base[case.param]]
        bad[case.slot] = value
    base[case.param] = bad
    args, opts = [], []
    for name, tokens in base.items():
        tokens = [t.format(**values) if "{" in t else t for t in tokens]
        if name == "--target":
            opts += [name, *tokens]
        elif name.startswith("--"):
            opts += [x for t in tokens for x in (name, t)]
        else:
            args += tokens
    return [*case.command, *args, *opts], value


def _names_it(case: Case, text: str, value: str) -> bool:
    """The error names the parameter or the offending value."""
    needles = {case.param, case.param.lstrip("-"), value}
    if case.kind in ("file", "store", "out_file", "out_dir"):
        needles.add(Path(value).name)
    else:
        with contextlib.suppress(ValueError):
            needles.add(f"{float(value):g}")
    return any(n and n in text for n in needles)


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_misuse(case: Case, sweep, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a relative default (``store``) stays in the sandbox
    argv, value = _argv(case, sweep, tmp_path)
    store = Path(sweep["values"]["STORE"])
    before = _snapshot(store)
    r = CliRunner().invoke(app, argv)
    text = r.stdout + r.stderr
    assert "Traceback" not in text
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise AssertionError(f"{argv}: uncaught {r.exception!r}") from r.exception
    assert r.exit_code in case.codes, f"exit {r.exit_code} for {argv}:\n{text}"
    errors = [ln for ln in text.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, f"{len(errors)} error lines for {argv}:\n{text}"
    assert _names_it(case, r.stderr, value), f"the error does not name {case.param}:\n{text}"
    assert _snapshot(store) == before, f"{argv} changed the store"
