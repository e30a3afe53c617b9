"""The sequence runner: frames in order, one subject skeleton, chunked resumable output, BVH that matches.

The two learnt models are stand-ins (a fixed linear softmax over the shape contexts, a zero
orientation): what is tested here is the runner, not the models; the masks are real renders.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from models.descriptors.shape_context import DescriptorConfig
from models.fit.skeleton_fit import SkeletonPrior
from models.pose.estimator import PoseEstimator


class _LinearParts:
    """A fixed linear softmax classifier over the shape-context features."""

    descriptor_config = DescriptorConfig(n_samples=150)

    def predict_proba(self, X):
        W = np.random.default_rng(0).normal(size=(X.shape[1], 31))
        z = X @ W
        z -= z.max(axis=1, keepdims=True)
        p = np.exp(z)
        return p / p.sum(axis=1, keepdims=True)


class _Upright:
    def predict(self, X):
        return np.zeros((len(X), 3))


@pytest.fixture(scope="module")
def rendered(body_model, tmp_path_factory):
    """A 9-frame walk of one subject as per-camera folders, and the rig JSON."""
    pytest.importorskip("pyrender")
    from datagen.mocap.motions import builtin_motions
    from datagen.render import make_renderer
    from models.body.skeleton import skin
    from models.hull.camera import save_rig
    from models.offline.camera_rigs import default_rig

    cams = default_rig(120, 90, f=105.0)
    root = tmp_path_factory.mktemp("seq")
    rig = save_rig(root / "rig.json", cams)
    m = {m.name: m for m in builtin_motions()}["walk"]
    coeffs = body_model.sample_coefficients(np.random.default_rng(3))
    h, _ = body_model.bones(coeffs)
    V = body_model.vertices(coeffs)
    rend = make_renderer("pyrender")
    folder = root / "masks"
    for f in range(9):
        verts = skin(V, h, body_model.weights_idx, body_model.weights_val, m.rotations[2 * f],
                     m.root_position[2 * f] * [0, 0, 1])
        for cam, mask in zip(cams, rend.render(verts, body_model.faces, cams), strict=True):
            (folder / cam.name).mkdir(parents=True, exist_ok=True)
            Image.fromarray(np.asarray(mask, dtype=np.uint8) * 255).save(folder / cam.name / f"{100 + f:06d}.png")
    return folder, rig, cams


def _estimator(body_model, subject_frames=4):
    return PoseEstimator(_Upright(), _LinearParts(), SkeletonPrior.from_body(body_model),
                         runtime={"voxel_size": 0.03, "subject_frames": subject_frames})


def _run(body_model, rendered, out, **kw):
    from models.hull.silhouettes import discover
    from models.pose.sequence import run_sequence

    folder, _, cams = rendered
    subject_frames = kw.pop("subject_frames", 4)
    seq = discover(folder, cams, frames=kw.pop("frames", None))
    return run_sequence(_estimator(body_model, subject_frames), seq, out, progress=False, **kw)


def test_sequence_outputs_and_bvh_agree_with_the_joints(body_model, rendered, tmp_path):
    from datagen.preview.rerender import motion_from_bvh
    from models.body.skeleton import h36m_from_bones, pose_skeleton

    res = _run(body_model, rendered, tmp_path / "out", chunk=4, smooth=(5, 2))
    z = np.load(res.npz)
    assert z["frames"].tolist() == list(range(100, 109))
    assert z["joints"].shape == (9, 17, 3) and z["rotations"].shape == (9, 31, 3, 3)
    assert z["part_centres"].shape == (9, 31, 3) and z["timings"].shape == (9, len(z["timing_names"]))
    assert z["subject_skeleton"].all() and z["subject_coeffs"].shape == (body_model.n_components,)
    # every frame, warm-up ones included, fitted on the one subject skeleton the BVH carries
    heads, R, root = motion_from_bvh(res.bvh)
    assert np.abs(heads - z["rest_heads"]).max() < 1e-5
    ph, pt = pose_skeleton(z["rest_heads"], z["rest_tails"], R, root)
    assert np.abs(h36m_from_bones(ph, pt) - z["joints"]).max() < 1e-4
    frames = sorted((tmp_path / "out" / "frames").glob("frame_*.json"))
    assert [f.name for f in frames] == [f"frame_{n:06d}.json" for n in range(100, 109)]
    d = json.loads(frames[0].read_text())
    assert np.allclose(d["joints_after_fit"], z["joints"][0], atol=1e-5) and d["subject_skeleton"]
    # a warm-up frame (fitted again on the subject skeleton) is refined again too, like every later frame
    records = [json.loads(f.read_text()) for f in frames]
    assert all(r["refined"] and "joints_skeleton_fit" in r for r in records), [r["refined"] for r in records]
    assert d["inputs"]["silhouettes"][0] == "C1/000100.png"
    s = json.loads((tmp_path / "out" / "sequence.json").read_text())
    assert s["frames"] == 9 and s["frames_per_s"] > 0 and s["smoothing"]["jitter_m_per_s2"] > 0
    # the frames estimated on the hull turned upside down: the same in the summary, the NPZ and each frame
    assert z["turned"].dtype == bool and z["turned"].shape == (9,)
    assert s["frames_upside_down"] == z["frames"][z["turned"]].tolist()
    assert [bool(r.get("turned", False)) for r in records] == z["turned"].tolist()
    # the smoothed motion is written beside the raw one (the filter's own test: tests/models/pose/test_smoothing.py;
    # the stand-in part model makes the raw motion jump, so how much smoothing lowers jitter is not a figure here)
    assert z["joints_smoothed"].shape == z["joints"].shape and not np.allclose(z["joints_smoothed"], z["joints"])
    assert res.bvh_smoothed is not None and res.bvh_smoothed.exists()
    # the body it was estimated on, in the summary and each frame's record
    assert s["subject"]["source"] == "silhouettes" and 1.2 < s["subject"]["stature_m"] < 2.3
    assert d["subject"] == s["subject"] and set(d["subject"]["bone_lengths_m"]) >= {"left_thigh", "right_shin"}
    assert d["body"] == s["subject"]              # a warm-up frame's joints are its refit on the subject's body
    assert sorted(p.name for p in (tmp_path / "out" / "chunks").iterdir()) == [f"chunk_{k:05d}.npz" for k in range(3)]


def test_interrupted_run_resumes_to_the_same_result(body_model, rendered, tmp_path):
    full = _run(body_model, rendered, tmp_path / "full", chunk=3)
    seen = []

    def stop_at_7(n, res, masks):
        seen.append(n)
        if n == 106:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(body_model, rendered, tmp_path / "cut", chunk=3, on_frame=stop_at_7)
    prog = json.loads((tmp_path / "cut" / "progress.json").read_text())
    assert prog["chunks_done"] == [0, 1] and prog["subject_coeffs"] is not None
    again = []
    res = _run(body_model, rendered, tmp_path / "cut", chunk=3, on_frame=lambda n, r, m: again.append(n))
    assert again == [106, 107, 108]                                   # finished chunks are not redone
    assert res.bvh.read_bytes() == full.bvh.read_bytes()
    a, b = np.load(full.npz), np.load(res.npz)
    for k in a.files:
        if k != "timings":
            assert np.array_equal(a[k], b[k]), k
    assert res.summary["frames_run_now"] == 3


def test_other_inputs_into_the_same_folder_are_refused(body_model, rendered, tmp_path):
    from models.pose.sequence import SequenceError

    _run(body_model, rendered, tmp_path / "o", chunk=5, frames=(100, 103, 1))
    with pytest.raises(SequenceError, match="another run"):
        _run(body_model, rendered, tmp_path / "o", chunk=5, frames=(100, 105, 1))


def test_sequence_shorter_than_the_warm_up_fits_the_subject_from_all_frames(body_model, rendered, tmp_path):
    res = _run(body_model, rendered, tmp_path / "s", chunk=2, frames=(100, 108, 4), subject_frames=10)
    z = np.load(res.npz)
    assert z["frames"].tolist() == [100, 104] and z["subject_skeleton"].all()
    assert np.abs(z["subject_coeffs"]).sum() > 0


def test_a_chunk_whose_masks_changed_is_posed_again(body_model, rendered, tmp_path):
    folder = rendered[0]
    first = _run(body_model, rendered, tmp_path / "c", chunk=3)
    seen = []
    p = folder / "C2" / "000107.png"                      # chunk 2; same pixels, other bytes
    w = folder / "C1" / "000101.png"                      # a warm-up frame: the skeleton may change
    original, w_orig = p.read_bytes(), w.read_bytes()
    try:
        Image.open(p).save(p, compress_level=1)
        assert p.read_bytes() != original
        res = _run(body_model, rendered, tmp_path / "c", chunk=3, on_frame=lambda n, r, m: seen.append(n))
        assert seen == [106, 107, 108] and res.bvh.read_bytes() == first.bvh.read_bytes()
        seen.clear()
        Image.open(w).save(w, compress_level=1)
        _run(body_model, rendered, tmp_path / "c", chunk=3, on_frame=lambda n, r, m: seen.append(n))
        assert seen == list(range(100, 109))
    finally:
        p.write_bytes(original)
        w.write_bytes(w_orig)


def test_one_frame_folder_is_a_sequence_of_one(body_model, rendered, tmp_path):
    """Today's input (one PNG per camera) into an output folder: a sequence of length 1 still gives the
    NPZ, a one-frame BVH, the subject skeleton from that frame, and smoothing is a no-op."""
    import shutil

    from datagen.mocap.bvh import load_bvh
    from models.hull.silhouettes import discover
    from models.pose.sequence import run_sequence

    folder, _, cams = rendered
    one = tmp_path / "one"
    one.mkdir()
    for c in cams:
        shutil.copy(folder / c.name / "000104.png", one / f"{c.name}.png")
    seq = discover(one, cams)
    assert seq.layout == "single" and seq.frames == [0]
    res = run_sequence(_estimator(body_model), seq, tmp_path / "out", smooth=(7, 2), progress=False)
    z = np.load(res.npz)
    assert z["joints"].shape == (1, 17, 3) and np.allclose(z["joints_smoothed"], z["joints"], atol=1e-9)
    assert load_bvh(res.bvh).n_frames == 1 and res.summary["jitter_m_per_s2"] == 0.0
    assert z["subject_skeleton"].all() and np.abs(z["subject_coeffs"]).sum() > 0


def test_a_damaged_progress_record_is_one_error_naming_it(body_model, rendered, tmp_path):
    from models.pose.sequence import SequenceError

    out = tmp_path / "o"
    _run(body_model, rendered, out, chunk=2, frames=(100, 103, 1))
    prog = json.loads((out / "progress.json").read_text())
    for bad, field in (([], "expected a JSON object"), ({**prog, "chunks_done": ["x"]}, "chunks_done"),
                       ({**prog, "chunk_digests": [1]}, "chunk_digests"), ("[" * 100_000, "progress record")):
        (out / "progress.json").write_text(bad if isinstance(bad, str) else json.dumps(bad))
        with pytest.raises(SequenceError, match=f"progress.json: .*{field}"):
            _run(body_model, rendered, out, chunk=2, frames=(100, 103, 1))


class _FlipsSometimes:
    """Yaw 0.2 rad, or 180 deg off for the frames first seen at the given positions (a regressor that
    cannot tell front from back on them); the same descriptor always gets the same answer."""

    def __init__(self, flip_at):
        self.flip_at, self.seen = set(flip_at), {}

    def predict(self, X):
        out = []
        for x in np.atleast_2d(X):
            flip = self.seen.setdefault(x.tobytes(), len(self.seen) in self.flip_at)
            out.append([0.0, 0.0, 0.2 + (np.pi if flip else 0.0)])
        return np.array(out)


def test_front_back_flips_are_resolved_along_the_sequence(body_model, rendered, tmp_path):
    from models.hull.silhouettes import discover
    from models.pose.sequence import run_sequence

    folder, _, cams = rendered
    yaws = {}
    for turn in (120.0, 0.0):
        # the random classifier's labels are unsure everywhere, and the upside-down hypothesis would turn
        # some frames over (yaw -0.2 of a body turned upside down): this test is about the yaw alone
        est = PoseEstimator(_FlipsSometimes([1, 4, 6]), _LinearParts(), SkeletonPrior.from_body(body_model),
                            runtime={"voxel_size": 0.03, "subject_frames": 4, "turn_hypothesis": False})
        carves, carve = [], est.carve
        est.carve = lambda *a, carve=carve, carves=carves: carves.append(1) or carve(*a)
        res = run_sequence(est, discover(folder, cams), tmp_path / f"out{turn:g}", progress=False,
                           max_turn_deg_s=turn)
        yaws[turn] = np.load(res.npz)["orientation"][:, 2]
        assert len(carves) == len(yaws[turn]) == 9                  # once a frame: the pre-pass's hulls are reused
        summary = json.loads((tmp_path / f"out{turn:g}" / "sequence.json").read_text())["yaw_flips"]
        assert summary["frames_turned_round_now"] == ([101, 104, 106] if turn else [])
    assert np.allclose(yaws[120.0], 0.2)                         # 1/30 s apart: a 180-degree jump is a flip
    assert np.allclose(np.abs(yaws[0.0] - 0.2)[[1, 4, 6]], np.pi) and np.allclose(yaws[0.0][[0, 2, 3, 5, 7, 8]], 0.2)
    with pytest.raises(Exception, match="another run"):          # the setting is part of what a rerun must match
        est = PoseEstimator(_FlipsSometimes([]), _LinearParts(), SkeletonPrior.from_body(body_model),
                            runtime={"voxel_size": 0.03, "subject_frames": 4, "turn_hypothesis": False})
        run_sequence(est, discover(folder, cams), tmp_path / "out0", progress=False, max_turn_deg_s=120.0)


def test_a_damaged_chunk_is_named(body_model, rendered, tmp_path):
    """A resumable record whose chunk file was cut short is refused naming the chunk, not an internal error."""
    from models.pose.sequence import SequenceError

    _run(body_model, rendered, tmp_path / "out", chunk=4, frames=(100, 103, 1))
    chunk = tmp_path / "out" / "chunks" / "chunk_00000.npz"
    chunk.write_bytes(chunk.read_bytes()[:100])
    with pytest.raises(SequenceError, match="chunk_00000.npz: a damaged chunk"):
        _run(body_model, rendered, tmp_path / "out", chunk=4, frames=(100, 103, 1))


def _same_outputs(a_out, b_out):
    a, b = np.load(a_out / "pose.npz"), np.load(b_out / "pose.npz")
    assert a.files == b.files
    for k in a.files:
        if k != "timings":
            assert np.array_equal(a[k], b[k]), k
    for fa in sorted((a_out / "frames").glob("frame_*.json")):
        ra, rb = json.loads(fa.read_text()), json.loads((b_out / "frames" / fa.name).read_text())
        ra.pop("timings_s"), rb.pop("timings_s")
        assert ra == rb, fa.name
    assert (a_out / "motion.bvh").read_bytes() == (b_out / "motion.bvh").read_bytes()


def test_worker_processes_give_the_same_outputs(body_model, rendered, tmp_path):
    one = _run(body_model, rendered, tmp_path / "one", chunk=3, max_turn_deg_s=120.0)
    two = _run(body_model, rendered, tmp_path / "two", chunk=3, max_turn_deg_s=120.0, workers=2)
    assert one.summary["workers"] == 1 and two.summary["workers"] == 2
    assert two.summary["frames_per_s_wall_now"] > 0
    _same_outputs(tmp_path / "one", tmp_path / "two")


def test_an_interrupted_run_with_workers_resumes_to_the_same_result(body_model, rendered, tmp_path):
    _run(body_model, rendered, tmp_path / "full", chunk=3)

    def stop_at_7(n, res, masks):
        if n == 106:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(body_model, rendered, tmp_path / "cut", chunk=3, on_frame=stop_at_7, workers=2)
    res = _run(body_model, rendered, tmp_path / "cut", chunk=3, workers=2)
    assert res.summary["frames_run_now"] == 3 and res.summary["workers"] == 2
    _same_outputs(tmp_path / "full", tmp_path / "cut")


def test_a_chunk_without_the_turned_field_reads_as_none_turned(tmp_path):
    from models.pose.sequence import ARRAYS, _read_chunk

    (tmp_path / "chunks").mkdir()
    arrays = {a: np.arange(3) for a in ARRAYS if a != "turned"}
    np.savez(tmp_path / "chunks" / "chunk_00000.npz", **arrays)
    got = _read_chunk(tmp_path, 0)
    assert set(got) == set(ARRAYS) and got["turned"].tolist() == [False, False, False]
