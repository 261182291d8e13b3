"""The MORFEO configuration imported from SPECULA's own parameter file, built and validated.

``morfeo-calib config import-specula tests/data/specula/params_morfeo_full.yml`` (SPECULA
1.1.0's full MORFEO file, vendored) writes our configuration; it is then built into a
fresh store and validated at full scale exactly as :mod:`bench.bench_fullnode` does for
``data/configs/morfeo.yaml`` (the same figures: wall time and peak RSS of the build and
of ``validate``, the plan's FLOP count, per-stage seconds, GEMM rates of the same run).
Written to ``bench/results/specula_import.json`` with the import's own report (the
unmapped-field lines, the assumptions) and the configuration's sizes.

The import maps SPECULA's global precision (its run option ``--precision``, default 1:
single) onto ``compute.dtype``; ``MORFEO_SPECULA_PRECISION=0`` builds the float64 variant.
About 40 minutes of both cores and ~20 GB of disk: run alone (``python -m bench.run
specula_import``). Environment: ``MORFEO_SPECULA_IMPORT_STORE`` (default: a temporary
directory, removed after), ``MORFEO_SPECULA_IMPORT_VALIDATE=0`` to skip the gate.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.bench_fullnode import build_and_validate
from bench.common import write_result
from morfeo_calib.config import derived, load_config

#: Not part of a plain ``make bench``: ``python -m bench.run specula_import``.
OPT_IN = True

PARAMS = (
    Path(__file__).resolve().parents[1] / "tests" / "data" / "specula" / "params_morfeo_full.yml"
)


def sizes(cfg) -> dict:
    """The problem's dimensions (what the FLOP count scales with)."""
    return {
        "dtype": cfg.compute.dtype,
        "lgs_slopes": sum(derived.n_slopes(cfg, w) for w in cfg.wfs if w.kind == "lgs"),
        "layer_modes": sum(ly.n_modes for ly in cfg.reconstruction),
        "reconstruction_layers": len(cfg.reconstruction),
        "dm_modes": sum(d.n_modes for d in cfg.dms),
        "atmosphere_layers": len(cfg.atmosphere.heights_m),
    }


def main() -> dict:
    keep = os.environ.get("MORFEO_SPECULA_IMPORT_STORE")
    root = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="specula_import_"))
    root.mkdir(parents=True, exist_ok=True)
    precision = os.environ.get("MORFEO_SPECULA_PRECISION", "1")
    config = root / "imported.yaml"
    exe = str(Path(sys.executable).with_name("morfeo-calib"))
    imp = subprocess.run(
        [exe, "config", "import-specula", str(PARAMS), "--out", str(config)]
        + ["--precision", precision],
        capture_output=True,
        text=True,
    )
    out: dict = {
        "specula_params": f"tests/data/specula/{PARAMS.name}",
        "import_exit": imp.returncode,
        "import_report": imp.stdout.splitlines(),
    }
    if imp.returncode == 0:
        out["sizes"] = sizes(load_config(config))
        validate = os.environ.get("MORFEO_SPECULA_IMPORT_VALIDATE", "1") != "0"
        out.update(build_and_validate(config, root, validate=validate))
    else:
        out["import_stderr"] = imp.stderr[-4000:]
    write_result("specula_import", out)
    if not keep:
        shutil.rmtree(root, ignore_errors=True)
    return out


if __name__ == "__main__":
    print(main())
