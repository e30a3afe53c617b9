"""The one place that decides how the runtime's kernels are compiled and which build runs.

Every compiled kernel module (``models/*/_*_kernels.py``, listed in ``KERNEL_MODULES``) imports its numba
decorators from here, never from numba directly; they are attributes resolved on first use, so importing
this module does not import numba. The algorithms obtain a kernel module through ``kernels(name)``:

- the ahead-of-time build (``models._aot_kernels``, one extension module made by ``python -m
  models._aot_build`` when the project is installed) when it exists and was built from the current kernel
  sources on this kind of CPU (``aot_status``): its functions need neither numba's import (~0.3 s CPU)
  nor its set-up and cache loads at the first kernel (~0.3-0.5 s);
- else the numba module itself (``cache=True``: compiled once into ``__pycache__``, loaded from there by
  later processes), as is every kernel when ``HULLFORGE_JIT=1``.

A build's function takes exactly the argument types it was compiled for (``_aot_build.signatures()``:
what the call sites pass); a call with any other types (dtype, dimensions, layout, alignment, a read-only array
where the kernel may write) runs the numba kernel instead, so both paths give the same results.
"""

from __future__ import annotations

import hashlib
import importlib
import itertools
import json
import logging
import os
import platform
import sys
from functools import cache
from pathlib import Path
from types import SimpleNamespace

import numpy as np

# (and numba's njit, types, cgutils, intrinsic, ir: module attributes, see ``__getattr__``)
__all__ = ["AOT_MODULE", "KERNEL_MODULES", "AotKernel", "aot_status", "arg_token", "kernels", "load_aot",
           "source_stamp"]

#: The kernel modules the ahead-of-time build compiles (their sources make its stamp).
KERNEL_MODULES = (
    "models.descriptors._kernels",
    "models.estimators._forest_kernels",
    "models.fit._kinematics_kernels",
    "models.fit._lm_kernels",
    "models.fit._meanshift_kernels",
    "models.fit._refine_kernels",
    "models.hull._carve_kernels",
    "models.hull._distance_kernels",
)
#: The extension module of the ahead-of-time build and its record (``<name>.json`` beside it).
AOT_MODULE = "models._aot_kernels"
#: Version of the record's layout; a record of another version is ignored.
AOT_FORMAT = 1
_HERE = Path(__file__).resolve().parent
_NUMBA_NAMES = {"njit": ("numba", "njit"), "types": ("numba", "types"), "cgutils": ("numba.core", "cgutils"),
                "intrinsic": ("numba.extending", "intrinsic"), "ir": ("llvmlite", "ir")}


def __getattr__(name: str):
    """numba's decorators for the kernel modules, imported when a kernel module first asks for them."""
    if name in _NUMBA_NAMES:
        mod, attr = _NUMBA_NAMES[name]
        value = getattr(importlib.import_module(mod), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def source_path(module: str) -> Path:
    """The source file of a module under ``models`` (found without importing it)."""
    return _HERE.joinpath(*module.split(".")[1:]).with_suffix(".py")


def _cpu_flags() -> str:
    """What the build's machine code assumes of the CPU: the first processor's flags (Linux), else the
    machine name."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("flags"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine() + " " + platform.processor()


def source_stamp() -> str:
    """sha256 over what a build's machine code depends on: every kernel source, the build's signatures
    (``_aot_build.py``), the Python and numpy versions and the CPU's flags."""
    h = hashlib.sha256()
    for module in (*KERNEL_MODULES, "models._aot_build"):
        h.update(module.encode() + b"\0" + source_path(module).read_bytes() + b"\0")
    h.update(f"{AOT_FORMAT} {sys.version} {np.__version__} {_cpu_flags()}".encode())
    return h.hexdigest()


_C, _F, _ALIGNED, _WRITEABLE = 0x1, 0x2, 0x100, 0x400     # numpy's array flag bits (``ndarray.flags.num``)
_LAYOUT = {"C": _C, "F": _F, "A": 0}
_I8, _U8, _F8, _B1 = np.dtype("<i8"), np.dtype("<u8"), np.dtype("<f8"), np.dtype("|b1")


def arg_token(v):
    """What a build's function is compiled for, of one argument: numba's type of it up to the array's
    writeability (an array: dtype, dimensions, then layout C / F / A, aligned and writeable as flag bits; a
    scalar: its dtype; a tuple: its items'). Built and called arguments are compared by these."""
    if isinstance(v, np.ndarray):
        n = v.flags.num                     # (constants, not the names above: this runs per argument per call)
        return (v.dtype, v.ndim, (1 if n & 0x1 else n & 0x2) | (n & 0x500))
    t = type(v)
    if t is bool or t is np.bool_:
        return _B1
    if t is int:
        return _I8 if -(1 << 63) <= v < (1 << 63) else _U8
    if t is float:
        return _F8
    if t is tuple:
        return ("tuple", *map(arg_token, v))
    if isinstance(v, np.generic):
        return v.dtype
    return repr(t)


def _keys(spec):
    """Every ``arg_token`` tuple a recorded argument spec accepts: a read-only array parameter takes a
    writeable array too (the kernel never writes it), a writeable one only a writeable array."""
    if spec[0] == "array":
        _, dtype, ndim, layout, aligned, readonly = spec
        bits = _LAYOUT[layout] | (_ALIGNED if aligned else 0)
        return [(np.dtype(dtype), ndim, bits | w) for w in ((0, _WRITEABLE) if readonly else (_WRITEABLE,))]
    if spec[0] == "tuple":
        return [("tuple", *k) for k in itertools.product(*map(_keys, spec[1]))]
    return [np.dtype(spec[1])]


class _AotNamespace(SimpleNamespace):
    """A kernel module's built kernels and constants; a name the build lacks is the numba module's."""

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(importlib.import_module(self.__dict__["__name__"]), name)


class AotKernel:
    """One kernel of the build: its compiled variants by argument tokens; a call whose arguments match
    none (or that names an argument) runs the numba kernel (``fallback`` counts them)."""

    __slots__ = ("__name__", "_jit", "fallback", "module", "variants")

    def __init__(self, module: str, name: str, variants: dict):
        self.module, self.__name__, self.variants = module, name, variants
        self._jit = None
        self.fallback = 0

    def __call__(self, *args, **kwargs):
        if not kwargs:
            fn = self.variants.get(tuple(map(arg_token, args)))
            if fn is not None:
                return fn(*args)
        self.fallback += 1
        if self._jit is None:
            logging.getLogger(__name__).debug("%s.%s: arguments of types it was not built for, numba's kernel runs",
                                              self.module, self.__name__)
            self._jit = getattr(importlib.import_module(self.module), self.__name__)
        return self._jit(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<AotKernel {self.module}.{self.__name__}: {len(self.variants)} argument types>"


@cache
def _aot() -> tuple[dict, str]:
    """``load_aot`` of the build beside this file, once per process."""
    return load_aot(_HERE / (AOT_MODULE.rsplit(".", 1)[1] + ".json"))


def load_aot(record: Path) -> tuple[dict, str]:
    """(module name -> namespace of its built kernels, why there are none) from a build's record: none
    unless the record's stamp is ``source_stamp()`` and the extension confirms it."""
    try:
        meta = json.loads(record.read_text())
    except (OSError, ValueError):
        return {}, "no build (run `python -m models._aot_build`)"
    if meta.get("format") != AOT_FORMAT or meta.get("stamp") != source_stamp():
        return {}, f"stale build: {record.name} was built from other kernel sources or for another machine"
    try:
        ext = importlib.import_module(AOT_MODULE)
    except ImportError as e:
        return {}, f"build not importable: {e}"
    if ext.aot_stamp() != int(meta["stamp"][:15], 16):
        return {}, f"stale build: {AOT_MODULE} is not the build {record.name} records"
    spaces = {}
    for module, entry in meta["modules"].items():
        ns = _AotNamespace(__name__=module,
                           **{k: tuple(v) if isinstance(v, list) else v for k, v in entry["constants"].items()})
        for name, variants in entry["kernels"].items():
            table = {}
            for v in variants:
                fn = getattr(ext, v["symbol"])
                for key in itertools.product(*map(_keys, v["args"])):
                    table[key] = fn
            setattr(ns, name, AotKernel(module, name, table))
        spaces[module] = ns
    return spaces, ""


def aot_status() -> str:
    """'' when the ahead-of-time build is used, else why not (``HULLFORGE_JIT=1``, none, stale)."""
    if os.environ.get("HULLFORGE_JIT") == "1":
        return "HULLFORGE_JIT=1"
    return _aot()[1]


def kernels(module: str):
    """The kernels of ``module`` (one of ``KERNEL_MODULES``): the ahead-of-time build's namespace when it is
    current and ``HULLFORGE_JIT`` is not 1, else the numba module. The same attribute names either way (its
    kernels and upper-case constants)."""
    if os.environ.get("HULLFORGE_JIT") != "1":
        ns = _aot()[0].get(module)
        if ns is not None:
            return ns
    return importlib.import_module(module)
