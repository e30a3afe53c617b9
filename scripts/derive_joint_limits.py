"""Derive the skeleton fit's joint limits from captured human motion and write ``models/joint_limits.json``.

Why data and not a textbook: the fit's limit term works in its own parametrisation (the axis-angle of a
bone's local rotation projected on the bone's flexion / abduction / twist axes, ``models.fit.skeleton_fit``),
where anatomical ranges in degrees do not translate one to one, and hand-set ranges rejected real
modern-dance poses. So every frame of every CMU file is retargeted onto the rig (the MakeHuman base mesh,
floor-referenced) and onto a population of body-model skeletons (the model's mean and samples drawn as
data generation draws its subjects), each limited bone's components are
collected, left and right pooled (a right bone's components in its mirrored frame are those of the
mirrored pose's left bone), and each range is [min - margin, max + margin], widened to contain 0: the
rig's rest pose is always allowed (the CMU clavicles never sit where the rig's rest ones do, yet the
fit starts from rest and the built-in motions keep them there). Why a population: the retarget aligns
bone directions, so a bone's local rotation depends on the rest skeleton, and the short neck bones'
rest directions differ by ~45 degrees between the base mesh and the body-model mean (the same captured
frame gave Neck1 flexion -0.31 rad on one and -1.32 on the other). The frames are the body-model mean's,
as in the fit. The margin covers skeletons outside the sampled ones and poses a little beyond the
captured ones.

    python scripts/derive_joint_limits.py [--cmu DIR] [--bodies 24] [--margin-deg 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from datagen.mocap.bvh import load_bvh  # noqa: E402
from datagen.mocap.retarget import RetargetConfig, retarget  # noqa: E402
from models.body.rotations import matrix_to_rotvec  # noqa: E402
from models.body.skeleton import BONE_INDEX, mirror_name  # noqa: E402
from models.fit.skeleton_fit import JOINT_LIMITS_FILE, JOINT_LIMITS_FORMAT, LIMITED_BONES, limit_frames  # noqa: E402
from models.offline.paths import shared_root  # noqa: E402
from models.store.files import write_json_atomic  # noqa: E402

DEFAULT_MARGIN_DEG = 5.0
DEFAULT_BODIES = 24


def components(rotations: np.ndarray, frames: np.ndarray) -> dict[str, np.ndarray]:
    """Left / centre bone -> (n, 3) (flexion, abduction, twist) components of (F, 31, 3, 3) local
    rotations, the right bone's (in its mirrored frame) stacked under the left one's."""
    out = {}
    for bone in LIMITED_BONES:
        rows = []
        for b in {bone, mirror_name(bone)}:
            i = BONE_INDEX[b]
            rows.append(matrix_to_rotvec(rotations[:, i]) @ frames[i].T)
        out[bone] = np.concatenate(rows)
    return out


def population_skeletons(n_bodies: int, seed: int = 0):
    """(name, heads, tails) rest skeletons: the base mesh, a default body model's mean and ``n_bodies``
    subjects drawn as the dataset builder draws them (uniform within 1.5 sigma); and the mean's own."""
    from datagen.body import assets
    from datagen.body.build import build
    from datagen.body.makehuman import floor_base_body
    from models.body.model import N_BODY, N_BONES

    base = floor_base_body(assets.mpfb2_dir())
    model = build(n_population=400, seed=0, progress=False)            # the default body model's recipe
    rng = np.random.default_rng(seed)
    coeffs = [np.zeros(len(model["sigma"]))] + [rng.uniform(-1.5, 1.5, len(model["sigma"])) * model["sigma"]
                                                for _ in range(n_bodies)]
    out = [("base_mesh", base.heads, base.tails)]
    for k, c in enumerate(coeffs):
        x = (model["mean"] + c @ model["components"])[N_BODY * 3:]
        out.append(("mean" if k == 0 else f"body_{k:02d}", x[: N_BONES * 3].reshape(N_BONES, 3),
                    x[N_BONES * 3:].reshape(N_BONES, 3)))
    return out, out[1]


def derive(files: list[Path], skeletons, frame_skeleton, margin: float, config: RetargetConfig | None = None):
    """Limits doc (``JOINT_LIMITS_FORMAT``) from BVH ``files`` retargeted onto each (name, heads, tails) of
    ``skeletons``, components in the frames of ``frame_skeleton`` (name, heads, tails)."""
    cfg = config or RetargetConfig(fps=None)
    frames = limit_frames(frame_skeleton[1], frame_skeleton[2], LIMITED_BONES)
    lo = {b: np.full(3, np.inf) for b in LIMITED_BONES}
    hi = {b: np.full(3, -np.inf) for b in LIMITED_BONES}
    argmin = {b: [None] * 3 for b in LIMITED_BONES}
    argmax = {b: [None] * 3 for b in LIMITED_BONES}
    used, n_frames = [], 0
    for path in files:
        bvh = load_bvh(path)
        for name, heads, tails in skeletons:
            m = retarget(bvh, heads, tails, cfg)
            comp = components(m.rotations, frames)
            for b, c in comp.items():
                for k in range(3):
                    if c[:, k].min() < lo[b][k]:
                        lo[b][k], argmin[b][k] = c[:, k].min(), f"{path.stem}@{name}"
                    if c[:, k].max() > hi[b][k]:
                        hi[b][k], argmax[b][k] = c[:, k].max(), f"{path.stem}@{name}"
        n_frames += m.n_frames
        used.append({"file": path.as_posix(), "frames": m.n_frames,
                     "sha256_16": hashlib.sha256(path.read_bytes()).hexdigest()[:16]})
    r = 6
    return {
        "format": JOINT_LIMITS_FORMAT,
        "parametrisation": "per bone: axis-angle of the local rotation (world-aligned rest frames) projected on "
                           "the bone's (flexion, abduction, twist) axes (models.fit.skeleton_fit.limit_frames); "
                           "radians; right bones use the mirrored frame and the left bone's row",
        "limits": {b: [[round(min(float(lo[b][k] - margin), 0.0), r), round(max(float(hi[b][k] + margin), 0.0), r)]
                       for k in range(3)] for b in LIMITED_BONES},
        "data_range": {b: [[round(float(lo[b][k]), r), round(float(hi[b][k]), r)] for k in range(3)]
                       for b in LIMITED_BONES},
        "extreme_file": {b: [[argmin[b][k], argmax[b][k]] for k in range(3)] for b in LIMITED_BONES},
        "provenance": {
            "script": "scripts/derive_joint_limits.py",
            "margin_rad": round(float(margin), r),
            "mirrored": True,
            "contains_rest_pose": True,
            "rest_skeletons": [name for name, _, _ in skeletons],
            "frames_from": frame_skeleton[0],
            "retarget": {"fps": cfg.fps, "drop_tpose": cfg.drop_tpose, "drop_calibration": cfg.drop_calibration},
            "n_files": len(used),
            "n_frames": n_frames,
            "files": used,
        },
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cmu", type=Path, default=shared_root() / "mocap" / "cmu",
                    help="folder whose */*.bvh files are used (default: the shared CMU set)")
    ap.add_argument("--margin-deg", type=float, default=DEFAULT_MARGIN_DEG)
    ap.add_argument("--bodies", type=int, default=DEFAULT_BODIES, help="sampled body-model subjects")
    ap.add_argument("--out", type=Path, default=JOINT_LIMITS_FILE)
    args = ap.parse_args(argv)
    files = sorted(args.cmu.glob("*/*.bvh"))
    if not files:
        print(f"{args.cmu}: no */*.bvh files", file=sys.stderr)
        return 2
    skeletons, frame_skeleton = population_skeletons(args.bodies)
    doc = derive(files, skeletons, frame_skeleton, np.radians(args.margin_deg))
    doc["provenance"]["body_model"] = "datagen.body.build.build(n_population=400, seed=0) (the default); " \
        f"subjects uniform within 1.5 sigma, numpy default_rng(0), {args.bodies} of them"
    for f in doc["provenance"]["files"]:                  # relative to the CMU folder: no local paths
        f["file"] = Path(f["file"]).relative_to(args.cmu).as_posix()
    doc["provenance"]["source"] = "../shared/mocap/cmu (CMU Graphics Lab Motion Capture Database, see its README)"
    write_json_atomic(args.out, doc)
    print(f"{args.out}: {len(doc['limits'])} bones from {doc['provenance']['n_files']} files, "
          f"{doc['provenance']['n_frames']} frames, margin {args.margin_deg} deg")
    for b, rows in doc["limits"].items():
        print(f"  {b:13s} " + "  ".join(f"[{lo:+.2f}, {hi:+.2f}]" for lo, hi in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
