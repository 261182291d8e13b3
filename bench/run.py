"""Run the benchmarks: ``python -m bench.run [NAME ...]`` (default: all).

Each module ``bench/bench_<name>.py`` defines ``main() -> dict`` and writes its result
with :func:`bench.common.write_result`. A module with ``OPT_IN = True`` (an hour-long
full-scale run) runs only when named.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path


def _opt_in(name: str) -> bool:
    return bool(getattr(importlib.import_module(f"bench.bench_{name}"), "OPT_IN", False))


def main(argv: list[str]) -> int:
    here = Path(__file__).resolve().parent
    names = sorted(
        m.name[len("bench_") :]
        for m in pkgutil.iter_modules([str(here)])
        if m.name.startswith("bench_")
    )
    wanted = argv or [n for n in names if not _opt_in(n)]
    unknown = sorted(set(wanted) - set(names))
    if unknown:
        print(f"unknown benchmark(s): {unknown}; available: {names}", file=sys.stderr)
        return 2
    for name in wanted:
        mod = importlib.import_module(f"bench.bench_{name}")
        print(f"== {name}", flush=True)
        result = mod.main()
        print(result, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
