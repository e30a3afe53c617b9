"""Build the runtime's kernels ahead of time into one extension module (``models._aot_kernels``).

    python -m models._aot_build [--out DIR] [-v]       # `make setup` and `.ci/run` run it after pip install

numba's ``pycc`` compiles each kernel of ``SIGNATURES`` from the numba kernel modules' own functions (the
same source, the same helpers and intrinsics), for exactly the argument types the call sites pass, and
for this machine's CPU model and features as numba's JIT targets them, so a built function returns the
same bits as its JIT twin. The module imports without numba; ``models._jit.kernels`` uses it only while
its record (``_aot_kernels.json``: the stamp of the sources it was built from, each function's argument
types, the modules' constants) matches the current sources. Nothing here runs at inference.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import tempfile
import time
from pathlib import Path

from models._jit import AOT_FORMAT, AOT_MODULE, KERNEL_MODULES, source_stamp
from models.store.files import write_json_atomic

_HERE = Path(__file__).resolve().parent


def signatures() -> dict:
    """module -> kernel -> [argument types of each compiled variant]: the types each call site passes
    (C-contiguous arrays; the cameras' K, R, t and distortion are read-only arrays)."""
    from numba import types as nt

    f4, f8, i4, i8, u1, u2, u4, b1 = nt.float32, nt.float64, nt.int32, nt.int64, nt.uint8, nt.uint16, nt.uint32, \
        nt.boolean

    def a(dtype, ndim=1, readonly=False):
        return nt.Array(dtype, ndim, "C", readonly=readonly)

    fit_args = nt.Tuple((a(i8, 2), a(f8, 2), a(i8, 2), a(i8, 2), a(f8, 2), a(f8, 3), a(f8, 3), a(f8, 2), a(i8),
                         a(u1, 3), a(f8, 2), a(i8), a(i8), a(f8)))
    return {
        "models.descriptors._kernels": {
            "pair_distance_sum": [(a(f4), a(f4), a(f4))],
            "shape_context_counts_all": [(a(f4), a(f4), a(f4), a(f4), i8, i8, i8, a(i4), f8, a(i4, 2))],
            "shape_context_counts": [(a(f4), a(f4), a(f4), a(i8), a(f4), i8, i8, i8, a(i4), f8, a(i4, 2))],
            "counts_to_rows": [(a(u2, 2), a(i8), i8)],
            "near_minus_pi_rows": [(a(f4), a(f4), a(i8))],
            "box_sums": [(a(i8, 2), a(f4, 2), i8, i8, i8)],
            "trilinear_rows": [(a(f4, 4), a(f8, 2))],
        },
        "models.estimators._forest_kernels": {
            "forest_accumulate": [(a(f4, 2), a(u4), a(f4), a(u2), a(i4), a(i8), a(f8, 2), i8, i8, i8, i8, b1)],
            "forest_layout": [(a(i8), a(i8), a(i8), a(i8), i8)],
            "forest_fill": [(a(i8), a(i8), a(i8), a(i4), a(u1), a(i8), a(i8), a(i8), a(i8), a(f8), a(i8), a(i4, 2),
                             a(u2), i8, i8, b1, i8)],
        },
        "models.fit._kinematics_kernels": {
            "pose_batch": [(a(f8, 2), a(f8, 2), a(f8, 2), a(i8), a(i8))],
            "aim_bones": [(a(f8), a(i8), a(i8), a(i8), a(f8, 2), a(f8, 2), a(f8, 2), a(f8, 2), a(i8), a(i8))],
        },
        "models.fit._lm_kernels": {
            "fit_residuals": [(a(f8, 2), a(f8, 3), a(i8, 2), a(f8, 2), a(f8, 2), a(f8), a(i8, 2), a(i8, 2), a(f8, 2),
                               a(f8, 3), a(f8, 3), a(f8, 2), f8, f8, f8, b1, b1)],
            "lm_fit": [(a(f8), a(f8), a(i8), a(f8, 2), a(f8, 2), a(i8), a(i8), a(f8, 2), a(f8), fit_args, a(f8),
                        f8, f8, f8, i8, f8, f8)],
        },
        "models.fit._meanshift_kernels": {
            "mean_shift_modes": [(a(f8, 2), a(f8, 2), a(f8), a(f8), a(f8, 2), i8, f8)],
        },
        "models.fit._refine_kernels": {
            "silhouette_residuals": [(a(f8, 3), a(i8, 2), a(f8, 2), a(f8, 2), a(f8), a(f8, 3), a(f8, 3), a(f8, 2),
                                      a(f8, 2), a(f8, 3), a(f8, 2), a(f8), a(i8, 2), a(f8, 2), a(f8, 3), a(i8),
                                      f8, f8, f8, f8, b1)],
            "render_capsules": [(a(f8, 2), a(i8, 2), a(f8, 2), a(f8, 2), a(f8, 2, True), a(f8, 2, True),
                                 a(f8, 1, True), a(f8, 1, True), i8, i8)],
            "signed_distance": [(a(b1, 2),)],
        },
        "models.hull._carve_kernels": {
            "integral_image": [(a(b1, 2),)],
            "octree_levels": [(a(f8), a(i8), f8, i8, a(f8, 3), a(f8, 2), a(f8, 3), a(f8, 2), a(b1), a(i8, 2),
                               a(i4, 3))],
            "lex_sorted": [(a(i4, 2),)],
            "centres_in_mask": [(a(f8, 2), a(f8, 2, True), a(f8, 1, True), b1, a(b1, 2))],
        },
        "models.hull._distance_kernels": {
            "hull_lookup": [(a(i8, 2), a(f8), f8, f8, i8, f8)],
            "hull_outside": [(f8, f8, f8, a(u1, 3), a(f8, 2), a(i8), a(i8), a(f8))],
        },
    }


def _spec(t) -> list:
    """The record's form of a numba argument type, which ``models._jit._keys`` reads."""
    from numba import types as nt
    from numba.np.numpy_support import as_dtype

    if isinstance(t, nt.Array):
        return ["array", as_dtype(t.dtype).str, t.ndim, t.layout, t.aligned, not t.mutable]
    if isinstance(t, nt.BaseTuple):
        return ["tuple", [_spec(x) for x in t.types]]
    return ["scalar", as_dtype(t).str]


def _constants(mod) -> dict:
    """A kernel module's upper-case numeric constants (what call sites read beside its kernels)."""
    ok = (int, float, bool)
    return {k: v for k, v in vars(mod).items() if k.isupper() and not k.startswith("_")
            and (isinstance(v, ok) or isinstance(v, tuple) and all(isinstance(x, ok) for x in v))}


def build(out_dir: Path = _HERE, verbose: bool = False) -> dict:
    """Compile ``signatures()`` into ``out_dir/_aot_kernels<ext suffix>`` and write its record beside it;
    returns the record. The extension is written before the record (both atomically): a reader sees the
    old pair, or a record whose stamp its module's ``aot_stamp`` confirms."""
    if "numba" not in sys.modules:
        os.environ.setdefault("NUMBA_CACHE_DIR", tempfile.mkdtemp(prefix="hullforge-aot-cache-"))
    from numba.core import codegen
    from numba.pycc import CC

    # numba's AOT target takes the CPU model's default features; its JIT takes the host's own. The same
    # features as the JIT make the same vector widths, so reassociated sums add in the same order.
    codegen.AOTCPUCodegen._customize_tm_features = lambda self: self._get_host_cpu_features()
    t0, c0 = time.perf_counter(), time.process_time()
    stamp = source_stamp()
    name = AOT_MODULE.rsplit(".", 1)[1]
    record = {"format": AOT_FORMAT, "stamp": stamp, "modules": {}}
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".aot-build-") as tmp:
        cc = CC(name)
        cc.output_dir = tmp
        cc.target_cpu = "host"
        cc.verbose = verbose
        sigs = signatures()
        assert sorted(sigs) == sorted(KERNEL_MODULES), "SIGNATURES and models._jit.KERNEL_MODULES differ"
        for module, kernels in sigs.items():
            mod = importlib.import_module(module)
            entry = {"constants": _constants(mod), "kernels": {}}
            for kernel, variants in kernels.items():
                entry["kernels"][kernel] = []
                for i, args in enumerate(variants):
                    symbol = f"{module.split('.', 1)[1].replace('.', '_')}__{kernel}__{i}"
                    cc.export(symbol, args)(getattr(mod, kernel).py_func)
                    entry["kernels"][kernel].append({"symbol": symbol, "args": [_spec(t) for t in args]})
            record["modules"][module] = entry
        stamp_int = int(stamp[:15], 16)

        def aot_stamp():
            return stamp_int

        cc.export("aot_stamp", "int64()")(aot_stamp)
        cc.compile()
        os.replace(Path(tmp) / cc.output_file, out_dir / cc.output_file)
    record["build"] = {"cpu_s": round(time.process_time() - c0, 1), "wall_s": round(time.perf_counter() - t0, 1),
                       "file": cc.output_file, "cpu": codegen.JITCPUCodegen._get_host_cpu_name(None)}
    write_json_atomic(out_dir / f"{name}.json", record)
    return record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=_HERE, help="directory of the module and its record")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    rec = build(args.out, args.verbose)
    n = sum(len(v) for m in rec["modules"].values() for v in m["kernels"].values())
    print(f"{AOT_MODULE}: {n} kernels in {rec['build']['file']} ({rec['build']['cpu_s']} s CPU, "
          f"{rec['build']['wall_s']} s wall)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
