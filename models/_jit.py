"""The one place that decides how the runtime's kernels are compiled.

numba is a hard dependency: every compiled kernel module (``models/*/_*_kernels.py``) imports its
decorators from here, never from numba directly. Kernels are compiled with ``cache=True`` so an installed
project compiles each once into ``__pycache__`` and later processes load the machine code. The kernel
modules are imported lazily by the algorithms they speed up, so ``import models`` does not pay numba's
import cost.
"""

from __future__ import annotations

from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["cgutils", "intrinsic", "ir", "njit", "types"]
