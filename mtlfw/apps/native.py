"""``python -m mtlfw.native``: build mtlfw's native CPU kernels now (rather than at first use)
and say what this machine runs them with.

    python -m mtlfw.native          # build (or find in the cache) and report
    python -m mtlfw.native --json   # the report as JSON

Exits 1 where the kernels cannot be built here (no compiler, a failed build, ``MTLFW_NATIVE=0``);
mtlfw then runs its PyTorch path, with the same numbers, slower.
"""

from __future__ import annotations

import json
import logging
import sys
import time


def report() -> dict:
    """The native kernels' state on this machine: built or why not, where, with what."""
    from mtlfw.ops import native
    from mtlfw.ops.native import build
    from mtlfw.ops.native.library import registered

    start = time.perf_counter()
    lib = native.get_lib()
    out = {"available": lib is not None, "seconds": round(time.perf_counter() - start, 2),
           "compiler": build.compiler(), "cache_dir": str(build._cache_dir())}
    if lib is None:
        out["error"] = native.build_error() or "disabled by MTLFW_NATIVE=0"
        return out
    out.update(library=str(build.library_path()), threading=native.threading_backend(),
               bf16_units=native.bf16_units(), operators=registered())
    return out


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    unknown = [a for a in argv if a != "--json"]
    if unknown:
        raise SystemExit(f"mtlfw native: unknown arguments {unknown}; usage: python -m mtlfw.native [--json]")
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    r = report()
    if "--json" in argv:
        print(json.dumps(r, indent=1))
    elif r["available"]:
        print(f"native CPU kernels ready ({r['seconds']:.1f} s): {r['library']}\n"
              f"  compiler {r['compiler']}, threads: {r['threading']}, bf16 units: {r['bf16_units'] or 'none'}\n"
              f"  {len(r['operators'])} custom operators: {', '.join(r['operators'])}")
    else:
        print(f"native CPU kernels unavailable: {r['error']}\n  mtlfw runs its PyTorch path (the same numbers, "
              f"slower); a C compiler (cc, gcc or clang, or $CC) builds them")
    raise SystemExit(0 if r["available"] else 1)


if __name__ == "__main__":
    main()
