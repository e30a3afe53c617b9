"""The ahead-of-time kernel build (``models._aot_build``, chosen by ``models._jit.kernels``): every built
kernel returns its numba twin's bits, a stale or missing build is never used, and with the build a frame
runs without importing numba. The tests of the build itself skip when it is absent (``make setup`` and CI
build it)."""

from __future__ import annotations

import copy
import importlib
import json
import struct
import subprocess
import sys
import textwrap
import types

import numpy as np
import pytest

from models import _aot_build, _jit
from tests import shared_paths

_STATUS = _jit._aot()[1]
requires_build = pytest.mark.skipif(bool(_STATUS), reason=f"{_STATUS or 'built'}: `python -m models._aot_build` "
                                    "(run by `make setup` and CI) builds it")


# ------------------------------------------------------------------ matching, stamps, fallback (no build needed)
@pytest.mark.parametrize("value", [
    np.zeros((3, 4)), np.zeros(5, np.float32), np.zeros((3, 4), order="F"), np.zeros((4, 6))[:, ::2],
    np.zeros((2, 3), bool), np.zeros(3, np.uint16), np.zeros((2, 2, 2), np.int32), np.zeros(0, np.int64),
    3, 2.5, True, np.float32(1.5), np.int64(7), np.bool_(False), np.float64(0.25),
    (np.zeros((2, 2), np.int64), np.zeros(3)),
])
def test_an_argument_token_is_what_numba_types_it(value):
    """A built variant accepts exactly the values numba would type as its signature (the writeable array
    and, for a read-only parameter, a writeable one too), so a call runs the code numba would run."""
    from numba import typeof

    t = typeof(value)
    assert _jit.arg_token(value) in _jit._keys(_aot_build._spec(t))
    if isinstance(value, np.ndarray):
        ro = value.view()
        ro.flags.writeable = False
        assert _jit.arg_token(ro) not in _jit._keys(_aot_build._spec(t))          # a kernel may write it
        assert _jit.arg_token(value) in _jit._keys(_aot_build._spec(typeof(ro)))  # it never writes this one
        other = value.astype(np.float32 if value.dtype != np.float32 else np.float64)
        assert _jit.arg_token(other) not in _jit._keys(_aot_build._spec(t))


def test_a_stale_or_missing_build_is_never_used(tmp_path, monkeypatch):
    """A record of other sources (or none) gives no namespace; ``kernels`` then is numba's module, as it
    is with ``HULLFORGE_JIT=1`` whatever the build."""
    rec = tmp_path / "_aot_kernels.json"
    assert _jit.load_aot(rec) == ({}, "no build (run `python -m models._aot_build`)")
    rec.write_text(json.dumps({"format": _jit.AOT_FORMAT, "stamp": "0" * 64, "modules": {}}))
    spaces, why = _jit.load_aot(rec)
    assert spaces == {} and why.startswith("stale build")
    rec.write_text(json.dumps({"format": _jit.AOT_FORMAT + 1, "stamp": _jit.source_stamp(), "modules": {}}))
    assert _jit.load_aot(rec)[1].startswith("stale build")

    monkeypatch.delenv("HULLFORGE_JIT", raising=False)
    monkeypatch.setattr(_jit, "_aot", lambda: ({}, why))
    numba_module = _jit.kernels("models.hull._carve_kernels")
    assert isinstance(numba_module, types.ModuleType) and numba_module.__name__ == "models.hull._carve_kernels"
    assert _jit.aot_status() == why
    fake = types.SimpleNamespace(integral_image=None)
    monkeypatch.setattr(_jit, "_aot", lambda: ({"models.hull._carve_kernels": fake}, ""))
    assert _jit.kernels("models.hull._carve_kernels") is fake and _jit.aot_status() == ""
    monkeypatch.setenv("HULLFORGE_JIT", "1")
    assert _jit.kernels("models.hull._carve_kernels") is numba_module and _jit.aot_status() == "HULLFORGE_JIT=1"


def test_the_stamp_changes_with_any_kernel_source_or_the_signatures(tmp_path, monkeypatch):
    copies = {}
    for m in (*_jit.KERNEL_MODULES, "models._aot_build"):
        p = tmp_path / (m + ".py")
        p.write_bytes(_jit.source_path(m).read_bytes())
        copies[m] = p
    real = _jit.source_stamp()
    monkeypatch.setattr(_jit, "source_path", lambda m: copies[m])
    assert _jit.source_stamp() == real
    for m in ("models.fit._lm_kernels", "models._aot_build"):
        text = copies[m].read_bytes()
        copies[m].write_bytes(text + b"\n")
        assert _jit.source_stamp() != real, m
        copies[m].write_bytes(text)
    assert _jit.source_stamp() == real


def test_every_kernel_the_algorithms_call_has_a_signature():
    """Each public kernel of a kernel module that code outside the kernel modules names is built (a name
    the build lacks would run numba's, see the next tests)."""
    import re

    from numba.core.registry import CPUDispatcher

    sigs = _aot_build.signatures()
    assert sorted(sigs) == sorted(_jit.KERNEL_MODULES)
    callers = "\n".join(p.read_text() for p in (shared_paths.REPO / "models").rglob("*.py")
                        if not re.fullmatch(r"_\w*kernels\.py", p.name))
    for module in _jit.KERNEL_MODULES:
        mod = importlib.import_module(module)
        public = {k for k, v in vars(mod).items() if isinstance(v, CPUDispatcher) and not k.startswith("_")
                  and v.__module__ == module}
        called = {k for k in public if re.search(rf"\.{k}\b", callers)}
        assert called, module
        assert called <= set(sigs[module]), (module, called - set(sigs[module]))


# ------------------------------------------------------------------ the build against numba (needs the build)
def _same(a, b) -> bool:
    """Bit for bit: arrays of the same dtype, shape and bytes; floats of the same bits."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and a.tobytes() == b.tobytes())
    if isinstance(a, tuple | list):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, float):
        return isinstance(b, float) and struct.pack("<d", a) == struct.pack("<d", b)
    return type(a) is type(b) and a == b


def _copy(value, owners=None):
    """A deep copy in which arrays that were views of one buffer are views of one copy (a kernel may be
    given a table and another dtype's view of it)."""
    owners = {} if owners is None else owners
    if isinstance(value, tuple | list):
        return type(value)(_copy(v, owners) for v in value)
    if not isinstance(value, np.ndarray):
        return copy.deepcopy(value)
    own = value
    while isinstance(own.base, np.ndarray):
        own = own.base
    if not (own.flags.c_contiguous or own.flags.f_contiguous):
        return value.copy()
    if id(own) not in owners:
        owners[id(own)] = own.copy(order="K")
    offset = value.__array_interface__["data"][0] - own.__array_interface__["data"][0]
    out = np.ndarray(value.shape, value.dtype, buffer=owners[id(own)], offset=offset, strides=value.strides)
    out.flags.writeable = value.flags.writeable
    return out


def _drive(body_model):
    """The runtime's stages on a synthetic frame (capsule-body masks of a rest pose seen by 4 cameras): the
    carve, shape contexts (every row, and some rows), a forest on them, the mean-shift, the skeleton fit
    with its hull stage, the refinement, the capsule renderer and the hull distance."""
    from sklearn.ensemble import RandomForestClassifier

    from models.descriptors.part_context import context_features
    from models.descriptors.shape_context import shape_context
    from models.estimators.forest import FlatForest
    from models.fit.meanshift import mean_shift
    from models.fit.refine import Refiner, prepare_views
    from models.fit.skeleton_fit import FREE_BONES, N_PARAMS, PART_MATRIX, SkeletonFitter, SkeletonPrior
    from models.hull.camera import intrinsics, look_at
    from models.hull.carve import carve
    from models.hull.distance import HullDistance

    prior = SkeletonPrior.from_body(body_model)
    fitter = SkeletonFitter(prior)
    truth = np.zeros(N_PARAMS)
    truth[:3] = prior.mean_heads[0]
    wrong = truth.copy()
    k = FREE_BONES.index("LeftArm")
    wrong[6 + 3 * k: 9 + 3 * k] = np.radians(35.0) * np.array([0.0, 1.0, 0.0])
    K = intrinsics(260.0, 240, 200)
    cams = [look_at((3.5 * np.cos(a), 3.5 * np.sin(a), 1.2), (0.0, 0.0, 0.9), K=K, size=(240, 200), name=f"C{i}")
            for i, a in enumerate(np.radians(30.0) + np.arange(4) * np.pi / 2)]
    ref = Refiner(fitter)
    masks = [ref.render(truth, c) for c in cams]
    hull = carve(masks, cams, (np.array([-1.0, -1.0, -0.1]), np.array([1.0, 1.0, 2.1])), 0.03)
    pts = hull.centres()
    rng = np.random.default_rng(0)
    sample = rng.choice(len(pts), size=min(400, len(pts)), replace=False)
    sc = shape_context(pts, sample, truth[:3], 0.3)
    shape_context(pts, sample, truth[:3], 0.3, rows=np.arange(0, len(sample), 7))
    labels = rng.integers(0, 31, len(sc))
    rf = RandomForestClassifier(n_estimators=3, max_depth=8, random_state=0).fit(sc, labels)
    probs = np.zeros((len(sc), 31))
    probs[:, rf.classes_] = FlatForest.from_sklearn(rf).predict_proba(sc)
    mean_shift(pts[sample], probs)
    context_features(probs, pts[sample])
    centres = PART_MATRIX @ fitter.pose(wrong)[1][0]
    centres[[13, 14, 15, 16]] += [0.25, 0.0, 0.0]
    fit = fitter.fit(centres, hull=hull)
    ref.refine(fit, centres, np.ones(len(centres)), prepare_views(masks, cams))
    HullDistance(hull).compiled(fit.joints[:5] + 0.3)


@requires_build
def test_every_built_kernel_returns_its_numba_twins_bits(body_model, monkeypatch):
    """Each kernel's built function and numba's, on the arguments the stages pass (up to 3 calls each,
    copied before the call): the same results and the same in-place writes, bit for bit; every built
    kernel is called and no call falls back to numba."""
    calls, fallbacks = {}, []
    run = _jit.AotKernel.__call__

    def record(self, *args):
        fn = self.variants.get(tuple(map(_jit.arg_token, args)))
        if fn is None:
            fallbacks.append(f"{self.module}.{self.__name__}")
            return run(self, *args)
        seen = calls.setdefault((self.module, self.__name__), [])
        if len(seen) < 3:
            before = _copy(args)
            out = fn(*args)
            seen.append((before, copy.deepcopy(args), out))
            return out
        return fn(*args)

    monkeypatch.setattr(_jit.AotKernel, "__call__", record)
    monkeypatch.delenv("HULLFORGE_JIT", raising=False)
    _drive(body_model)
    assert not fallbacks, fallbacks
    built = {(m, k) for m, ks in _aot_build.signatures().items() for k in ks}
    assert set(calls) == built, built - set(calls)
    for (module, name), seen in sorted(calls.items()):
        twin = getattr(importlib.import_module(module), name)
        for before, after, out in seen:
            args = _copy(before)
            assert _same(twin(*args), out), f"{module}.{name}: results differ"
            bad = [i for i, (x, y) in enumerate(zip(args, after, strict=True)) if not _same(x, y)]
            assert not bad, f"{module}.{name}: in-place writes to arguments {bad} differ"


@requires_build
def test_a_call_of_other_types_runs_numbas_kernel():
    """A built function does not convert its arguments: other dtypes (or a named argument) run numba's
    kernel, with the same result; a kernel the build lacks is numba's."""
    ns = _jit.kernels("models.hull._carve_kernels")
    mask = np.zeros((5, 7), bool)
    mask[1:3, 2:5] = True
    k = ns.integral_image
    before = k.fallback
    got = k(mask.astype(np.uint8))
    assert k.fallback == before + 1
    np.testing.assert_array_equal(got, k(mask))
    assert k.fallback == before + 1 and int(got[-1, -1]) == 6
    np.testing.assert_array_equal(k(mask=mask), got)                 # a named argument: numba's too
    assert k.fallback == before + 2
    numba_module = importlib.import_module("models.hull._carve_kernels")
    assert ns.cube_states is numba_module.cube_states                # not built (octree_levels calls it)


_ONE_FRAME = textwrap.dedent("""
    import json, sys
    import numpy as np
    import models
    from models.pose.estimator import PoseEstimator
    from models._jit import aot_status
    est = PoseEstimator.load(artifacts_root=sys.argv[1])
    cams = models.load_rig(sys.argv[2])
    from models.fit.refine import Refiner
    from models.fit.skeleton_fit import N_PARAMS, SkeletonFitter
    p = np.zeros(N_PARAMS)
    p[:3] = est.prior.mean_heads[0]
    ref = Refiner(SkeletonFitter(est.prior))
    masks = [ref.render(p, c) for c in cams]
    r = est.estimate(masks, cams)
    print(json.dumps({"numba": "numba" in sys.modules, "llvmlite": "llvmlite" in sys.modules,
                      "status": aot_status(), "joints": np.asarray(r.joints).shape}))
""")


def one_frame_imports(artifacts, rig, env=None) -> dict:
    """What a fresh process that estimates one frame (capsule masks of the rest pose) imported."""
    import os

    env = {**{k: v for k, v in os.environ.items() if k != "HULLFORGE_JIT"}, **(env or {})}
    r = subprocess.run([sys.executable, "-c", _ONE_FRAME, str(artifacts), str(rig)], cwd=shared_paths.REPO,
                       capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@requires_build
@pytest.mark.slow
def test_a_one_frame_estimate_with_the_build_does_not_import_numba(tiny_trained, monkeypatch):
    monkeypatch.delenv("HULLFORGE_JIT", raising=False)
    got = one_frame_imports(tiny_trained.artifacts, tiny_trained.dataset / "rig.json")
    assert got == {"numba": False, "llvmlite": False, "status": "", "joints": [17, 3]}
    forced = one_frame_imports(tiny_trained.artifacts, tiny_trained.dataset / "rig.json", {"HULLFORGE_JIT": "1"})
    assert forced["numba"] and forced["status"] == "HULLFORGE_JIT=1"
