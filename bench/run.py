"""``make bench``: run every ``bench/bench_*.py`` module's ``run()``; each writes its JSON under bench/results/.

Usage: ``python -m bench.run [name ...]`` (names without the ``bench_`` prefix; default: all).
"""

from __future__ import annotations

import importlib
import json
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    names = argv if argv is not None else sys.argv[1:]
    here = Path(__file__).parent
    modules = sorted(p.stem for p in here.glob("bench_*.py"))
    if names:
        modules = [m for m in modules if m[len("bench_"):] in names]
    failed = []
    for mod in modules:
        t0 = time.perf_counter()
        print(f"== {mod}", flush=True)
        try:
            result = importlib.import_module(f"bench.{mod}").run()
        except Exception as exc:  # one failing bench should not hide the others' numbers
            print(f"{mod} failed: {exc!r}", file=sys.stderr)
            failed.append(mod)
            continue
        print(json.dumps(result, indent=1)[:2000])
        print(f"== {mod} done in {time.perf_counter() - t0:.1f} s", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
