"""Write a dense held-out sequence of a dataset as per-camera PNG folders, with its true joints.

The default dataset keeps ~3 frames per (subject, sequence), too sparse to judge a tracker; this renders
consecutive frames of one of its *test* sequences (a test subject doing a test motion, the dataset's own
retargeting and body model) through the dataset's base rig with pyrender, so `hullforge pose` can run
on it as a real capture would arrive. Usage:

    python scripts/sequence_demo.py data/default OUT_DIR [--frames 60] [--sequence 02_02]

Writes OUT_DIR/<camera>/<frame>.png and OUT_DIR/truth.npz (joints (F, 17, 3) metres, frame numbers).
The person stays at the motion's own root (no wrap), facing the motion's own heading.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--sequence", default=None, help="a test sequence name (default: the first)")
    args = ap.parse_args(argv)

    from PIL import Image

    from datagen.dataset.build import subject_coefficients
    from datagen.mocap.bvh import load_bvh
    from datagen.mocap.retarget import RetargetConfig, retarget
    from datagen.render import make_renderer
    from models.body.model import load_body_model
    from models.body.skeleton import h36m_from_bones, pose_skeleton, skin
    from models.hull.camera import load_rig

    man = json.loads((args.dataset / "manifest.json").read_text())
    tests = [t for t in man["tasks"] if t["split"] == "test" and not t["sequence"].endswith("_mirror")]
    if args.sequence:
        tests = [t for t in tests if t["sequence"] == args.sequence]
    if not tests:
        raise SystemExit(f"{args.dataset}: no test sequence {args.sequence or ''}")
    task = tests[0]
    seq = man["sequences"][task["sequence"]]
    body = load_body_model()
    bound = float(man["config"]["subjects"].get("shape_bound", 1.5))
    coeffs = subject_coefficients(body, man["seed"], task["subject"], bound)
    heads, tails = body.bones(coeffs)
    fps = float(man["config"]["motions"]["fps"])
    motion = retarget(load_bvh(Path(seq["root"]) / seq["source"]), heads, tails, RetargetConfig(fps=fps))
    start = min(task["start"], max(0, motion.n_frames - args.frames))
    frames = range(start, min(start + args.frames, motion.n_frames))
    cams = load_rig(args.dataset / "rig.json")
    centre = motion.root_position[start, :2].copy()            # put the person in the capture volume
    rend = make_renderer("pyrender")
    rest = body.vertices(coeffs)
    truth = []
    for n in frames:
        root = motion.root_position[n].copy()
        root[:2] -= centre
        verts = skin(rest, heads, body.weights_idx, body.weights_val, motion.rotations[n], root)
        for cam, m in zip(cams, rend.render(verts, body.faces, cams), strict=True):
            (args.out / cam.name).mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.asarray(m, dtype=np.uint8) * 255).save(args.out / cam.name / f"{n:06d}.png")
        h, t = pose_skeleton(heads, tails, motion.rotations[n], root)
        truth.append(h36m_from_bones(h, t))
    np.savez(args.out / "truth.npz", joints=np.stack(truth), frames=np.array(list(frames)), fps=fps,
             subject=task["subject"], sequence=task["sequence"])
    print(f"wrote {len(truth)} frames of S{task['subject']} {task['sequence']} to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
