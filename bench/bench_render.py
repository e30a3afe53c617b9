"""Per-frame cost of the data-generation front end at 640 x 480 on the default 4-camera rig: Blender
posing and the numpy skinning that replaces it for pyrender (with their largest vertex difference),
Blender 4-view silhouettes (Cycles, the reference; Workbench for comparison) and pyrender (OSMesa) 4-view
silhouettes, base body driven by a real CMU motion (retargeted). Medians over >= 20 frames after one
warm-up frame (first renders build caches). The machine is shared: the 1-minute load average is
recorded beside the numbers.

    python -m bench.bench_render [--frames 30]   -> bench/results/render.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "render.json"
CMU_FILE = Path("/work/shared/mocap/cmu/mb_verbatim/01_01.bvh")


def _motion(heads, tails, n_frames: int, rng: np.random.Generator):
    """(F, 31, 3, 3) rotations and (F, 3) root positions: a CMU file if the mocap code exists, else random."""
    try:
        from datagen.mocap import bvh, retarget

        if CMU_FILE.exists():
            m = retarget.retarget(bvh.load_bvh(CMU_FILE, max_frames=4 * n_frames + 1), heads, tails)
            step = max(1, m.n_frames // n_frames)
            return m.rotations[::step][:n_frames], m.root_position[::step][:n_frames], str(CMU_FILE)
    except ImportError:
        pass
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(rng.normal(scale=0.35, size=(n_frames * 31, 3))).as_matrix()
    root = np.tile(heads[0] + np.array([0.0, 0.0, 0.9]), (n_frames, 1))
    return R.reshape(n_frames, 31, 3, 3), root, "random rotations (sigma 20 deg)"


def _stats(ts) -> dict:
    a = np.asarray(ts[1:]) * 1e3  # drop the warm-up frame
    return {"median_ms": round(float(np.median(a)), 2), "p90_ms": round(float(np.percentile(a, 90)), 2),
            "first_ms": round(float(ts[0] * 1e3), 2), "n": int(a.size)}


def run(n_frames: int = 30, width: int = 640, height: int = 480, out: Path | None = RESULTS) -> dict:
    """Time the stages; write the JSON to ``out`` (atomic) unless it is None, like every bench."""
    result = _measure(n_frames, width, height)
    if out is not None:
        write(result, out)
    return result


def _measure(n_frames: int, width: int, height: int) -> dict:
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    import bpy

    from datagen.blender import scene as bs
    from datagen.render import make_renderer
    from models.offline.camera_rigs import default_rig

    n_frames = max(int(n_frames), 21)
    bs.reset()
    t = time.perf_counter()
    body = bs.base_body()
    build_s = time.perf_counter() - t
    rot, root, source = _motion(body.rest_heads, body.rest_tails, n_frames, np.random.default_rng(0))
    faces = _faces(body)
    cams = default_rig(width, height, f=560.0 * width / 640.0)
    blender, pyr = make_renderer("blender"), make_renderer("pyrender")
    workbench = make_renderer("blender", engine="BLENDER_WORKBENCH")
    from models.body.skeleton import skin

    rest = _rest_arrays()
    t_pose, t_np, np_err, t_bl, t_pr, t_wb, ious = [], [], [], [], [], [], []
    for f in range(len(rot)):
        t0 = time.perf_counter()
        verts, _ = body.pose(rot[f], root[f])
        t1 = time.perf_counter()
        vn = skin(rest["vertices"], rest["heads"], rest["weights_idx"], rest["weights_val"], rot[f], root[f])
        t_np.append(time.perf_counter() - t1)
        np_err.append(float(np.abs(vn - verts).max()))
        t1 = time.perf_counter()
        mb = blender.render(verts, faces, cams)
        t2 = time.perf_counter()
        mp = pyr.render(verts, faces, cams)
        t3 = time.perf_counter()
        workbench.render(verts, faces, cams)
        t_wb.append(time.perf_counter() - t3)
        t_pose.append(t1 - t0)
        t_bl.append(t2 - t1)
        t_pr.append(t3 - t2)
        ious.extend(float((a & b).sum() / max((a | b).sum(), 1)) for a, b in zip(mb, mp, strict=True))
    blender.close()
    workbench.close()
    pyr.close()
    bs.reset()
    import pyrender

    return {
        "what": "per-frame wall time, base body, default 4-camera rig",
        "image_size": [width, height], "views": len(cams), "frames": len(rot), "motion": source,
        "n_vertices": int(body.n_vertices), "n_faces": int(len(faces)),
        "blender_build_body_s": round(build_s, 3),
        "blender_pose": _stats(t_pose),
        "numpy_skinning_pose": _stats(t_np),
        "numpy_vs_blender_vertices_max_m": max(np_err),
        "blender_render_4_views": _stats(t_bl),
        "pyrender_render_4_views": _stats(t_pr),
        "blender_workbench_render_4_views": _stats(t_wb),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "iou_blender_vs_pyrender": {"min": round(min(ious), 5), "median": round(float(np.median(ious)), 5)},
        "versions": {"bpy": bpy.app.version_string, "pyrender": pyrender.__version__,
                     "numpy": np.__version__, "python": sys.version.split()[0]},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _rest_arrays() -> dict:
    """The base body's rest arrays (what ``datagen.blender.scene.base_body`` builds), for the numpy skinning."""
    from datagen.body import assets
    from datagen.body.makehuman import floor_base_body

    b = floor_base_body(assets.mpfb2_dir())
    return {"vertices": b.vertices, "heads": b.heads, "weights_idx": b.weights_idx, "weights_val": b.weights_val}


def _faces(body) -> np.ndarray:
    """(F, 3) triangles of the Blender body mesh, read back from Blender (what was actually built)."""
    me = body.mesh_object.data
    idx = np.empty(len(me.loops), dtype=np.int32)
    me.loops.foreach_get("vertex_index", idx)
    return idx.reshape(-1, 3)


def write(result: dict, path: Path = RESULTS) -> Path:
    from models.store.files import write_json_atomic

    return write_json_atomic(path, result, indent=1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_render", description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=30, help="frames to time (>= 21; first is warm-up)")
    args = ap.parse_args(argv)
    res = run(args.frames)
    print(json.dumps(res, indent=1))
    print(RESULTS)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
