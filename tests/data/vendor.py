"""Rebuild the vendored test fixtures under ``tests/data`` from the shared data folder.

Usage: ``python tests/data/vendor.py /path/to/shared`` (default ``../shared``). Every file is copied
byte for byte, except that BVH files listed with a frame cap keep only their first frames: the hierarchy
and the kept frame lines are the source's bytes (line ends included); only the ``Frames:`` count changes.
Prints the table of the README (source sha256, vendored sha256, frames kept).
"""

from __future__ import annotations

import hashlib
import re
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

#: shared-relative path -> frames kept (None = whole file)
BVH = {
    "mocap/cmu/mb_verbatim/01_01.bvh": 400,
    "mocap/cmu/mb_verbatim/35_17.bvh": None,
    "mocap/cmu/mb_verbatim/05_08.bvh": 240,
    "mocap/cmu/mb_verbatim/05_11.bvh": 240,
    "mocap/cmu/mb_converted_from_amc/02_02.bvh": None,
    "mocap/cmu/mb_converted_from_amc/13_17.bvh": 400,
    "mocap/cmu/mb_modified/02_01.bvh": None,
    "mocap/cmu/daz_verbatim/05_01.bvh": 480,
    "mocap/cmu/daz_verbatim/08_01.bvh": None,
    "mocap/cmu/amc2bvh_raw_verbatim/16_01.bvh": None,
}
VERBATIM = [
    "mocap/cmu/README.md",
    "cameras/README.md",
    "cameras/h36m_4cam_videopose3d.json",
    "cameras/humaneva_I_C1C3_extrinsics_videopose3d.json",
    "cameras/shelf_5cam_voxelpose_calibration_shelf.json",
    "cameras/campus_3cam_voxelpose_calibration_campus.json",
    "silhouettes/README.md",
    "silhouettes/middlebury_dinoSparseRing/README.txt",
    "silhouettes/middlebury_dinoSparseRing/dinoSR_par.txt",
    "silhouettes/middlebury_dinoSparseRing/dinoSR_good_silhouette_images.txt",
    *[f"silhouettes/middlebury_dinoSparseRing/silhouettes/dinoSR{i:04d}_sil.png" for i in range(1, 17)],
    "realcapture/README.md",
    "realcapture/tsinghua_lkB/CalibParamsB.txt",
    *[f"realcapture/tsinghua_lkB/masks/lkB_000{i}_segmented.png" for i in range(20)],
]


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def trim_bvh(data: bytes, keep: int) -> bytes:
    """The first ``keep`` frames of a BVH file, every kept byte the source's."""
    m = re.search(rb"Frames:([ \t]*)(\d+)", data)
    declared = int(m.group(2))
    if keep >= declared:
        return data
    head_end = data.index(b"\n", data.index(b"Frame Time:", m.end())) + 1
    lines = data[head_end:].splitlines(keepends=True)
    rows = [ln for ln in lines if ln.strip()]
    assert len(rows) >= declared, "source is truncated"
    out = lines[: lines.index(rows[keep - 1]) + 1] if keep else []
    header = data[: m.start(2)] + str(keep).encode() + data[m.end(2):head_end]
    return header + b"".join(out)


def main(shared: Path) -> None:
    rows = []
    for rel, keep in BVH.items():
        src = (shared / rel).read_bytes()
        out = src if keep is None else trim_bvh(src, keep)
        dst = HERE / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(out)
        n = int(re.search(rb"Frames:[ \t]*(\d+)", out).group(1))
        rows.append((rel, sha(src), sha(out), "whole file" if out == src else f"first {n} frames"))
    for rel in VERBATIM:
        dst = HERE / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shared / rel, dst)
        rows.append((rel, sha((shared / rel).read_bytes()), sha(dst.read_bytes()), "whole file"))
    index = (shared / "mocap/cmu/INDEX.tsv").read_text().splitlines()
    keep = [index[0]] + [ln for ln in index[1:] if f"mocap/cmu/{ln.split(chr(9))[0]}" in BVH]
    (HERE / "mocap/cmu/INDEX.tsv").write_text("\n".join(keep) + "\n")
    print("| file | kept | source sha256 | vendored sha256 |\n|---|---|---|---|")
    for rel, a, b, what in rows:
        print(f"| `{rel}` | {what} | `{a}` | `{b if b != a else 'same'}` |")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE.parents[2] / "shared")
