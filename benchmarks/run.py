"""Run every benchmark (benchmarks/bench_*.py) and print its table.

Usage: .venv/bin/python benchmarks/run.py [NAME ...]   e.g. `render centroid`
Each bench module has a ``main(argv=None)`` that prints its own table.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    names = list(sys.argv[1:] if argv is None else argv)
    files = sorted(HERE.glob("bench_*.py"))
    if names:
        files = [f for f in files if f.stem.removeprefix("bench_") in names]
        if not files:
            print(f"no benchmark named {names}; have: {[f.stem[6:] for f in sorted(HERE.glob('bench_*.py'))]}")
            return 2
    status = 0
    for f in files:
        print(f"\n=== {f.stem} ===", flush=True)
        t0 = time.perf_counter()
        spec = importlib.util.spec_from_file_location(f.stem, f)
        mod = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(mod)
            mod.main([])
        except Exception as exc:  # report and go on with the next benchmark
            print(f"{f.stem} failed: {type(exc).__name__}: {exc}")
            status = 1
        print(f"({f.stem}: {time.perf_counter() - t0:.1f} s)", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main())
