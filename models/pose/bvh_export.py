"""BVH writer for motions on the project's 31-bone rig (``models.body.skeleton``): estimated poses out.

The file is a conventional BVH: Y up, the character facing +Z, joints named as the CMU MotionBuilder
rig, offsets in metres (``scale`` changes the unit: 100 for centimetres), the root with
``Xposition Yposition Zposition Zrotation Xrotation Yrotation`` and every other joint with the three
rotations in that order (CMU's). Our frame is Z up facing -Y, so a point is written as
v_bvh = M^T v_ours and a rotation as M^T R M, with M = [[1,0,0],[0,0,-1],[0,1,0]] (the inverse of
``datagen.mocap.retarget.M_BVH``). Blender's importer (default axes forward -Z, up Y) maps it back
to our world coordinates exactly.

Our local rotations are already in world-aligned rest frames, which is the BVH convention, so no
rest-pose correction is needed: joint j sits at p_parent + G_parent @ OFFSET_j. Leaf bones get an
End Site at their tail (the head top is ``Head``'s tail). Euler angles are unwrapped along time so a
channel never jumps by 360 degrees.

Why a hand-written writer: BVH is a few lines of text; the readers we target (ours, Blender) need no
more, and this keeps ``models`` free of a mocap dependency.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.body.skeleton import BONES, PARENTS

#: Ours (Z up, faces -Y) <- BVH (Y up, faces +Z): v_ours = M v_bvh.
M_BVH = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")


def euler_zxy_degrees(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) degrees (z, x, y) with R = Rz @ Rx @ Ry, unwrapped along axis 0."""
    from scipy.spatial.transform import Rotation

    shape = R.shape[:-2]
    flat = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    import warnings

    with warnings.catch_warnings():          # gimbal lock only loses the split between two angles
        warnings.simplefilter("ignore", UserWarning)
        ang = Rotation.from_matrix(flat).as_euler("ZXY", degrees=True).reshape(shape + (3,))
    if len(shape) >= 1 and shape[0] > 1:
        ang = np.degrees(np.unwrap(np.radians(ang), axis=0))
    return ang


def bvh_text(rest_heads, rest_tails, rotations, root_position, fps: float, scale: float = 1.0,
             precision: int = 6) -> str:
    """The BVH file text for F frames.

    rest_heads/rest_tails (31, 3) metres (the rest skeleton the rotations were fitted on); rotations
    (F, 31, 3, 3) local, world-aligned rest frames; root_position (F, 3) metres (Hips head).
    """
    heads = np.asarray(rest_heads, dtype=np.float64)
    tails = np.asarray(rest_tails, dtype=np.float64)
    rot = np.asarray(rotations, dtype=np.float64)
    if rot.ndim == 3:
        rot = rot[None]
    root = np.asarray(root_position, dtype=np.float64).reshape(-1, 3)
    F = rot.shape[0]
    if heads.shape != (len(BONES), 3) or tails.shape != heads.shape or rot.shape[1:] != (len(BONES), 3, 3):
        raise ValueError(f"bvh_text: expected (31, 3) rest heads/tails and (F, 31, 3, 3) rotations, got "
                         f"{heads.shape}, {tails.shape}, {rot.shape}")
    if root.shape[0] != F:
        raise ValueError(f"bvh_text: {F} frames of rotations but {root.shape[0]} root positions")
    if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(root)) and np.isfinite(fps) and fps > 0):
        raise ValueError("bvh_text: rotations, root positions and fps must be finite (fps > 0)")
    Mt = M_BVH.T
    to_bvh = heads @ Mt.T * scale                                  # rest heads, BVH axes
    end = (tails - heads) @ Mt.T * scale
    fmt = f"{{:.{precision}f}}"

    def vec(v):
        return " ".join(fmt.format(x + 0.0) for x in v)

    children = {i: [int(c) for c in np.flatnonzero(PARENTS == i)] for i in range(len(BONES))}
    lines = ["HIERARCHY"]

    def emit(i, depth):
        ind = "  " * depth
        p = PARENTS[i]
        off = to_bvh[i] if p < 0 else to_bvh[i] - to_bvh[p]
        lines.append(f"{ind}{'ROOT' if p < 0 else 'JOINT'} {BONES[i]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET {vec(off)}")
        ch = ROOT_CHANNELS if p < 0 else JOINT_CHANNELS
        lines.append(f"{ind}  CHANNELS {len(ch)} {' '.join(ch)}")
        if children[i]:
            for c in children[i]:
                emit(c, depth + 1)
        else:
            lines.append(f"{ind}  End Site")
            lines.append(f"{ind}  {{")
            lines.append(f"{ind}    OFFSET {vec(end[i])}")
            lines.append(f"{ind}  }}")
        lines.append(f"{ind}}}")

    emit(0, 0)
    order = []                                                    # file order of joints (depth first)

    def walk(i):
        order.append(i)
        for c in children[i]:
            walk(c)

    walk(0)
    local_bvh = np.einsum("ij,fnjk,kl->fnil", Mt, rot[:, order], M_BVH)
    ang = euler_zxy_degrees(local_bvh)                             # (F, 31, 3)
    pos = root @ Mt.T * scale
    cols = np.concatenate([pos, ang.reshape(F, -1)], axis=1)
    lines += ["MOTION", f"Frames: {F}", f"Frame Time: {1.0 / fps:.12g}"]
    lines += [" ".join(fmt.format(x + 0.0) for x in row) for row in cols]
    return "\n".join(lines) + "\n"


def write_bvh(path, rest_heads, rest_tails, rotations, root_position, fps: float, scale: float = 1.0) -> Path:
    """Write :func:`bvh_text` atomically; returns the path."""
    from models.store.files import write_bytes_atomic

    return write_bytes_atomic(Path(path), bvh_text(rest_heads, rest_tails, rotations, root_position, fps,
                                                   scale).encode("ascii"))
