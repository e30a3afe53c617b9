"""Pose a whole multi-view sequence: frames in order, the subject's skeleton, chunked resumable output.

Frames go through ``PoseEstimator`` in order. The first ``subject_frames`` frames (``PoseSettings``)
are fitted with the mean skeleton while their joint estimates are collected; once the
subject's skeleton is known those frames are fitted again with it, so every frame of the output (and
the BVH, which has one skeleton) uses the same skeleton. A sequence shorter than that fits the subject
from all its frames at the end.

Each frame's voxel sample is drawn from its own generator ``(seed, frame number)``, so a frame's result
does not depend on which frames ran before it in this process: a resumed run writes the same bytes as
an uninterrupted one.

Workers (``workers``): the orientation pre-pass, each frame up to and including its own refinement, and
the warm-up frames' refits on the subject's body run in forked worker processes (they share the loaded
models). What depends on the frames before (the tracked solve, the warm-up's shape fits, the subject's
estimate: ``PoseEstimator.complete``) runs in this process in frame order; frames after the warm-up are
handed out once the subject's body is known. The results are the same as with no workers (only the
timings differ): every process holds BLAS to one thread, since on a frame's small matrices a second
thread only spins.

Output folder (every file written atomically):
- ``frames/frame_<n>.json``: the per-frame JSON of ``hullforge pose`` (plus frame number and inputs);
- ``chunks/chunk_<k>.npz`` and ``progress.json``: the resumable record; a rerun with the same inputs
  skips finished chunks, except a chunk whose mask files changed (sha256), which is posed again (all of
  them when a warm-up frame changed: the skeleton comes from those); a rerun with other frames, file
  names, cameras, models or settings into the same folder is refused;
- ``pose.npz``: all frames (:data:`ARRAYS`), ``motion.bvh`` (and ``motion_smoothed.bvh`` when
  smoothing), ``sequence.json``: the summary (frames/s, stage timings, jitter).
"""

from __future__ import annotations

import io
import json
import logging
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path
from time import perf_counter

import numpy as np

from models.errors import HullforgeError
from models.fit.skeleton_fit import SkeletonFitter, fit_subject_skeleton
from models.hull.silhouettes import MaskError, MaskSequence, check_hull
from models.pose.estimator import STAGES, PoseEstimator, euler_to_matrix
from models.store.files import write_bytes_atomic, write_json_atomic

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
#: ``PoseEstimator.subject_source`` values a progress record may restore.
SUBJECT_SOURCES = ("joints", "silhouettes", "silhouettes of bent frames", "given")
TIMING_NAMES = ("read",) + STAGES + ("total",)
#: Per-frame arrays of ``pose.npz`` (leading axis: frames), with ``frames`` the frame numbers.
ARRAYS = ("frames", "joints", "joints_before", "part_centres", "part_confidence", "orientation", "root",
          "rotations", "fit_root", "params", "timings", "n_voxels", "subject_skeleton", "turned")


class SequenceError(HullforgeError):
    """A sequence run that cannot start or go on (e.g. the output folder holds another run)."""


@dataclass
class SequenceOutput:
    """Paths and the summary of a finished run."""

    folder: Path
    npz: Path
    bvh: Path
    summary: dict
    bvh_smoothed: Path | None = None


def _fingerprint(seq: MaskSequence, est: PoseEstimator, chunk: int, seed: int, given: bool,
                 max_turn_deg_s: float = 0.0) -> dict:
    """What must match for a rerun to continue a run (file contents are checked per chunk)."""
    files = [seq.names(k) for k in range(len(seq))]
    return {"frames": list(seq.frames), "cameras": [c.name for c in seq.cameras], "files": files,
            "models": {k: [v.get("name"), v.get("version")] for k, v in est.cards.items()},
            "chunk": int(chunk), "seed": int(seed), "given_orientation": given,
            "subject_frames": est.settings.subject_frames, "fixed_subject": est.subject_coeffs is not None,
            "max_turn_deg_s": float(max_turn_deg_s)}


#: Bytes of hulls the orientation pre-pass keeps for the pose pass (~0.3 MB a frame: ~800 frames), so
#: those frames are carved once; the rest are carved again.
HULL_CACHE_BYTES = 256 * 2**20


def resolved_orientations(est: PoseEstimator, seq: MaskSequence, fps: float, max_turn_deg_s: float,
                          progress: bool = True, keep: dict | None = None,
                          keep_bytes: int = HULL_CACHE_BYTES, keep_only=None, pool=None) -> dict[int, np.ndarray]:
    """{frame number: angles} for the frames whose predicted yaw is turned round by the sequence's
    front/back resolution (``models.pose.yaw_sequence``): a first pass of carve + cylindrical descriptor +
    regressor over every frame (~35 ms a frame), so a rerun resolves them alike. ``keep``: a dict that
    receives {index: (hull, carve seconds)} for the first frames (of ``keep_only``, indices, when given),
    up to ``keep_bytes`` of voxels. pool: a ``_Pool`` whose workers carve the frames."""
    from tqdm.auto import tqdm

    from models.pose.yaw_sequence import resolve_flips

    def wanted(i: int) -> bool:
        return keep is not None and (keep_only is None or i in keep_only)

    if pool is not None:
        frames = pool.ordered(_worker_orientation, [(i, wanted(i)) for i in range(len(seq))])
    else:
        frames = (_orientation(est, seq, i, wanted(i)) for i in range(len(seq)))
    angles = []
    kept = 0
    for i, (a, carved) in enumerate(tqdm(frames, total=len(seq), unit="frame", desc="orientation",
                                         disable=None if progress else True)):
        if carved is not None and kept + carved[0].ijk.nbytes <= keep_bytes:
            keep[i] = carved
            kept += carved[0].ijk.nbytes
        angles.append(a)
    yaw, flipped = resolve_flips([a[2] for a in angles], np.asarray(seq.frames, dtype=np.float64) / fps,
                                 max_turn_deg_s)
    return {int(seq.frames[i]): np.r_[angles[i][:2], yaw[i]] for i in np.flatnonzero(flipped)}


def _orientation(est: PoseEstimator, seq: MaskSequence, i: int, keep: bool):
    """(angles, (hull, carve seconds) or None) of frame ``i``: carve + the regressor (the pre-pass)."""
    t0 = perf_counter()
    hull = est.carve(seq.read(i), seq.cameras)
    t = perf_counter() - t0
    if len(hull) < 2:
        raise MaskError(f"frame {seq.frames[i]} ({seq.folder}): the visual hull has {len(hull)} voxels: do "
                        "the silhouettes and the cameras match (names, calibration)?")
    return est.predicted_orientation(hull.centres()), ((hull, t) if keep else None)


def _chunk_digest(seq: MaskSequence, idx) -> str:
    """sha256 over the names and bytes of a chunk's mask files: a rerun redoes a chunk whose masks changed."""
    import hashlib

    h = hashlib.sha256()
    for i in idx:
        for name, f in zip(seq.names(i), seq.files[i], strict=True):
            try:
                data = f.read_bytes()
            except OSError as e:
                raise MaskError(f"{f}: cannot read: {e.strerror or e}") from None
            h.update(name.encode() + b"\0" + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()


def _frame_record(frame: int, res, subject: bool, read_s: float) -> dict:
    t = dict(res.timings)
    t["read"] = read_s
    t["total"] = sum(t.get(k, 0.0) for k in STAGES) + read_s
    return {"frames": frame, "joints": res.joints, "joints_before": res.joints_before,
            "part_centres": res.part_centres, "part_confidence": res.part_confidence,
            "orientation": res.orientation, "root": res.root, "rotations": res.fit.rotations,
            "fit_root": res.fit.root, "params": res.fit.params,
            "timings": np.array([t.get(k, 0.0) for k in TIMING_NAMES]), "n_voxels": len(res.hull),
            "subject_skeleton": subject, "turned": bool(res.turned)}


def _refit(est: PoseEstimator, fitter: SkeletonFitter, res, views=None):
    """The frame fitted again on the subject skeleton (same weights and start as ``estimate_hull``), and
    refined again against ``views`` = (masks, cameras) when its first estimate was refined, from the
    skeleton fit and from that first refined pose (the lower cost wins)."""
    t0 = perf_counter()
    conf = res.part_confidence
    weights = conf / max(np.median(conf), 1e-12)
    fit = fitter.fit(res.part_centres, weights=weights, orientation=euler_to_matrix(res.orientation), hull=res.hull)
    t = dict(res.timings)
    t["fit"] = t.get("fit", 0.0) + perf_counter() - t0
    final = fit
    if res.refined and views is not None:
        t0 = perf_counter()
        # the frame's first refined pose (on its own body, tracked) is the second start
        final = est.refine(fit, res.part_centres, weights, *views, fitter=fitter, previous=res.fit.params)
        t["refine"] = t.get("refine", 0.0) + perf_counter() - t0
    t["total"] = sum(t.get(k, 0.0) for k in STAGES)
    return replace(res, joints=final.joints, fit=final, joints_fit=fit.joints, refined=final is not fit, timings=t)


def write_results_bvh(est: PoseEstimator, results: list, on_subject: list[bool], path, fps: float) -> Path:
    """One sequence's PoseResults as a BVH on one rest skeleton, as :func:`run_sequence` writes it.

    Frames fitted before the subject skeleton was known (``on_subject`` False) are fitted again on it,
    so every frame's rotations belong to the skeleton the file declares. If the estimator never reached
    the subject skeleton (a sequence shorter than the warm-up), it is settled from the frames it saw now
    (``PoseEstimator.finish_subject``: their own shapes, or their joints).
    """
    from models.pose.bvh_export import write_bvh

    coeffs = est.finish_subject()           # the subject's body from the frames seen (their shapes or joints)
    if coeffs is None:
        coeffs = fit_subject_skeleton(est.prior, np.stack([r.joints_before for r in results]))
    fitter = est.fitter_for(coeffs)
    final = [r if ok and est.subject_coeffs is not None else _refit(est, fitter, r)
             for r, ok in zip(results, on_subject, strict=True)]
    heads, tails = est.prior.skeleton(coeffs)
    return write_bvh(path, heads, tails, np.stack([r.fit.rotations for r in final]),
                     np.stack([r.fit.root for r in final]), fps)


def _chunk_range(k: int, chunk: int, n: int) -> range:
    return range(k * chunk, min(n, (k + 1) * chunk))


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _stack(records: list[dict]) -> dict:
    return {k: np.stack([np.asarray(r[k]) for r in records]) for k in ARRAYS}


def _read_progress(out: Path, seq: MaskSequence, est: PoseEstimator, chunk: int, fp: dict):
    """(chunks done, their digests, subject coefficients or None) of an earlier run into ``out``.

    A chunk whose masks changed since is not done; when that is a warm-up chunk (and the skeleton is not
    fixed), nothing is: the subject skeleton comes from those frames.
    """
    prog_path = out / "progress.json"
    fixed = est.subject_coeffs is not None
    subject = est.subject_coeffs
    if not prog_path.exists():
        return set(), {}, subject
    try:
        prog = json.loads(prog_path.read_text())
    except (OSError, ValueError, RecursionError) as e:
        raise SequenceError(f"{prog_path}: cannot read the progress record: {e}") from None
    if not isinstance(prog, dict):
        raise SequenceError(f"{prog_path}: expected a JSON object (the progress record); delete it to start over")
    if prog.get("version") != FORMAT_VERSION or prog.get("input") != fp:
        raise SequenceError(f"{out}: holds results of another run (other inputs, models or settings); "
                            "choose another output folder or delete it")
    try:
        digests = {int(k): str(v) for k, v in (prog.get("chunk_digests") or {}).items()}
        done = {int(k) for k in prog.get("chunks_done", [])
                if 0 <= int(k) and (out / "chunks" / f"chunk_{int(k):05d}.npz").exists()}
    except (TypeError, ValueError, AttributeError, OverflowError):
        raise SequenceError(f"{prog_path}: fields 'chunks_done' / 'chunk_digests': expected chunk numbers "
                            "(and their digests); delete the file to start over") from None
    changed = {k for k in done if digests.get(k) != _chunk_digest(seq, _chunk_range(k, chunk, len(seq)))}
    if changed:
        log.warning("%s: the masks of chunk(s) %s changed since they were posed: posing them again", out,
                    sorted(changed))
        done -= changed
    warm_chunks = set(range(-(-min(est.settings.subject_frames, len(seq)) // chunk)))
    if changed & warm_chunks and not fixed:
        log.warning("%s: warm-up frames changed, so the subject skeleton may: posing every frame again", out)
        done = set()
    elif prog.get("subject_coeffs") is not None and not fixed:
        subject = np.asarray(prog["subject_coeffs"], dtype=np.float64)
        est.set_subject(subject)
        source = prog.get("subject_source")
        if source in SUBJECT_SOURCES:           # where the run's body came from, not "given" by the record
            est.subject_source = source
    digests = {k: v for k, v in digests.items() if k in done}
    if done:
        log.info("%s: resuming, %d of %d chunks done", out, len(done), -(-len(seq) // chunk))
    return done, digests, subject


class _Run:
    """The state of one :func:`run_sequence` call: finished frames, chunks still to write, the warm-up."""

    def __init__(self, est: PoseEstimator, seq: MaskSequence, out: Path, chunk: int, fp: dict, on_frame):
        self.est, self.seq, self.out, self.chunk, self.fp, self.on_frame = est, seq, out, chunk, fp, on_frame
        self.pool = None            # a _Pool whose workers refit the warm-up, when the run has one
        self.fixed = est.subject_coeffs is not None
        self.done, self.digests, self.subject = _read_progress(out, seq, est, chunk, fp)
        n_chunks = -(-len(seq) // chunk)
        self.todo = [k for k in range(n_chunks) if k not in self.done]
        self.final: dict[int, dict] = {}
        self.buffer: list[tuple[int, object, list | None]] = []     # warm-up results awaiting the subject skeleton

    def needed(self) -> list[int]:
        """Frames to compute: every frame of an unfinished chunk; while the subject is unknown, also the
        warm-up frames (their joint estimates make the skeleton) even if their chunk is done."""
        n = len(self.seq)
        warm = self.est.settings.subject_frames
        return sorted({i for k in self.todo for i in _chunk_range(k, self.chunk, n)}
                      | (set(range(min(warm, n))) if self.subject is None and self.todo else set()))

    def in_todo(self, i: int) -> bool:
        return any(i in range(k * self.chunk, (k + 1) * self.chunk) for k in self.todo)

    def finalize(self, i: int, res, masks, on_subject: bool) -> None:
        seq, est = self.seq, self.est
        self.final[i] = _frame_record(seq.frames[i], res, on_subject, res.timings.get("read", 0.0))
        n = seq.frames[i]
        d = res.to_dict()
        d["frame"] = int(n)
        d["subject_skeleton"] = bool(on_subject)
        d["subject"] = est.subject_body()
        d["inputs"] = {"silhouettes": seq.names(i), "cameras": [c.name for c in seq.cameras]}
        if masks is not None:           # the measure without ground truth, while the masks are at hand
            from models.pose.containment import mask_containment

            d["containment"] = mask_containment(res.joints, masks, seq.cameras)
        d["models"] = {k: {"name": v.get("name"), "version": v.get("version")} for k, v in est.cards.items()}
        write_json_atomic(self.out / "frames" / f"frame_{n:06d}.json", d)
        if self.on_frame is not None:
            self.on_frame(n, res, masks)

    def flush_chunks(self) -> None:
        """Write every unfinished chunk whose frames are all final, and the progress record after each."""
        for k in list(self.todo):
            idx = _chunk_range(k, self.chunk, len(self.seq))
            if all(i in self.final for i in idx):
                data = _npz_bytes(_stack([self.final.pop(i) for i in idx]))
                write_bytes_atomic(self.out / "chunks" / f"chunk_{k:05d}.npz", data)
                self.done.add(k)
                self.todo.remove(k)
                self.digests[k] = _chunk_digest(self.seq, idx)
                write_json_atomic(self.out / "progress.json", {
                    "version": FORMAT_VERSION, "input": self.fp, "chunks_done": sorted(self.done),
                    "chunk_digests": {str(c): self.digests[c] for c in sorted(self.done)},
                    "subject_coeffs": None if self.subject is None or self.fixed
                    else np.asarray(self.subject).tolist(), "subject_source": self.est.subject_source})

    def release(self, coeffs) -> None:
        """The warm-up frames fitted again on the subject skeleton ``coeffs``, and finalized."""
        est = self.est
        fitter = est.fitter_for(coeffs)
        last = None
        if self.pool is not None:
            refits = self.pool.ordered(_worker_refit, [(np.asarray(coeffs, dtype=np.float64), r, m)
                                                       for _, r, m in self.buffer])
        else:
            refits = (_refit(est, fitter, r, None if m is None else (m, self.seq.cameras)) for _, r, m in self.buffer)
        body = est.subject_body()           # what the refits were estimated on (not the first pass's body)
        for (i, _, masks), last in zip(self.buffer, refits, strict=True):
            last = replace(last, body=body)
            if self.in_todo(i):
                self.finalize(i, last, masks, True)
        if last is not None:        # the next frame tracks from what the output holds (a resumed run does too)
            est.set_track(last.fit.params if last.refined else None)
        self.buffer.clear()

    def accept(self, i: int, res, masks) -> None:
        """Frame ``i``'s result: finalized, or kept until the warm-up ends (then all are released)."""
        if self.subject is None:
            self.buffer.append((i, res, masks))
            if self.est.subject_coeffs is not None:                 # the warm-up just completed
                self.subject = np.asarray(self.est.subject_coeffs, dtype=np.float64)
                self.release(self.subject)
        elif self.in_todo(i):
            self.finalize(i, res, masks, True)

    def end_warm_up(self) -> None:
        """A sequence shorter than the warm-up: the subject skeleton from all the frames it has."""
        if self.buffer:
            est = self.est
            self.subject = est.finish_subject()
            if self.subject is None:        # resumed with the warm-up's own frames done: their joints
                self.subject = fit_subject_skeleton(est.prior, np.stack([r.joints_before for _, r, _ in self.buffer]))
                est.set_subject(self.subject)
            self.release(self.subject)
            self.flush_chunks()


def _pose_frame(est: PoseEstimator, seq: MaskSequence, i: int, seed: int, carved, orientation):
    """(PoseResult, masks) of frame ``i``: read, carve (or ``carved``: the pre-pass's (hull, carve
    seconds)), check, estimate."""
    from models.descriptors.shape_context import sample_voxels
    from models.hull.carve import DEFAULT_BOUNDS

    b = est.settings.bounds
    bounds = DEFAULT_BOUNDS if b is None else tuple(np.asarray(x, dtype=np.float64) for x in b)
    n = seq.frames[i]
    t0 = perf_counter()
    masks = seq.read(i)
    t_read = perf_counter() - t0
    t0 = perf_counter()
    hull, t_carve = carved or (est.carve(masks, seq.cameras), None)
    where = f"frame {n} ({seq.folder})"
    check_hull(hull, bounds, est.settings.voxel_size, where=where)
    if len(hull) < 2:
        raise MaskError(f"{where}: the visual hull has {len(hull)} voxels: do the silhouettes and the "
                        "cameras match (names, calibration)?")
    t_carve = perf_counter() - t0 if t_carve is None else t_carve
    idx = sample_voxels(len(hull), est.descriptor_config.n_samples, np.random.default_rng([int(seed), int(n)]))
    res = est.estimate_hull(hull, timings={"carve": t_carve, "read": t_read}, sample_index=idx,
                            orientation=orientation, silhouettes=masks, cameras=seq.cameras)
    return res, masks


#: (estimator, sequence, seed) of the run whose workers are being forked: they inherit it.
_WORKER: tuple | None = None


def _worker_start() -> None:
    from models.threads import one_blas_thread_now

    one_blas_thread_now()
    est = _WORKER[0]
    est.deferred = True


def _worker_orientation(i: int, keep: bool):
    est, seq, _ = _WORKER
    return _orientation(est, seq, i, keep)


def _use_subject(est: PoseEstimator, subject) -> None:
    if (est.subject_coeffs is None) != (subject is None) or (
            subject is not None and not np.array_equal(est.subject_coeffs, subject)):
        est.set_subject(subject)


def _worker_frame(i: int, subject, carved, orientation):
    """Frame ``i`` on the body ``subject`` (None: the mean, the warm-up), up to what depends on the frames
    before it (``PoseEstimator.complete``, which the caller runs in frame order)."""
    est, seq, seed = _WORKER
    _use_subject(est, subject)
    res, masks = _pose_frame(est, seq, i, seed, carved, orientation)
    return res, masks


def _worker_refit(subject, res, masks):
    """A warm-up frame fitted again on the subject's body (``_refit``)."""
    est, seq, _ = _WORKER
    _use_subject(est, subject)
    return _refit(est, est.fitter_for(subject), res, None if masks is None else (masks, seq.cameras))


class _Pool:
    """Forked worker processes (they inherit the loaded models) whose results come back in order."""

    def __init__(self, executor, workers: int):
        self.pool, self.workers, self.window = executor, workers, 4 * workers

    @classmethod
    def start(cls, est: PoseEstimator, seq: MaskSequence, seed: int, workers: int) -> _Pool | None:
        """The pool, or None where it cannot help: one worker, no fork, or settings that make a frame
        depend on the one before beyond what ``PoseEstimator.complete`` runs (warm starts, yaw continuity)."""
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if workers < 2 or "fork" not in mp.get_all_start_methods() or est.warm_start or est.settings.yaw_hypotheses:
            return None
        global _WORKER
        _WORKER = (est, seq, int(seed))
        try:
            executor = ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_worker_start)
            executor.submit(int, 0).result()        # fork now, while _WORKER holds this run
        finally:
            _WORKER = None
        return cls(executor, workers)

    def ordered(self, fn, items):
        """fn(*item) for each item, in order, at most ``window`` in flight."""
        from collections import deque
        from itertools import islice

        items = iter(items)
        pending = deque(self.pool.submit(fn, *it) for it in islice(items, self.window))
        while pending:
            yield pending.popleft().result()
            pending.extend(self.pool.submit(fn, *it) for it in islice(items, 1))

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def _stored_params(out: Path, run: _Run, i: int, chunk: int) -> np.ndarray | None:
    """Frame ``i``'s final params from a finished chunk (the track a resumed run continues), else None."""
    k = i // chunk
    if i < 0 or k not in run.done:
        return None
    return np.asarray(_read_chunk(out, k)["params"][i - k * chunk], dtype=np.float64)


def _read_chunk(out: Path, k: int) -> dict:
    """A finished chunk's arrays (:data:`ARRAYS`); SequenceError naming the file when it is damaged."""
    path = out / "chunks" / f"chunk_{k:05d}.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {a: z[a] for a in ARRAYS if a != "turned"}
            # a record without the field holds no frame of the upside-down hypothesis
            out["turned"] = z["turned"] if "turned" in z.files else np.zeros(len(out["frames"]), dtype=bool)
            return out
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise SequenceError(f"{path}: a damaged chunk of the resumable record ({type(e).__name__}: {e}); delete "
                            f"it (or the folder) and rerun to pose its frames again") from None


def run_sequence(est: PoseEstimator, seq: MaskSequence, out, chunk: int = 25, seed: int = 0, fps: float = 30.0,
                 smooth: tuple[int, int] | None = None, progress: bool = True, on_frame=None,
                 orientations=None, max_turn_deg_s: float = 0.0, workers: int = 0) -> SequenceOutput:
    """Pose every frame of ``seq`` into the folder ``out`` (see the module docstring); resumes a run.

    smooth: (window, order) of the Savitzky-Golay filter (``models.pose.smoothing``) for the smoothed
    outputs, None for none. on_frame(frame number, PoseResult, masks): called once per frame when its
    result is final (pictures); not called for frames finished by an earlier run. orientations:
    {frame number: (3,) radians} to use instead of the regressor (ground truth, the paper's "GT" rows).
    max_turn_deg_s > 0 (without ``orientations``): the regressor's front/back flips are resolved along
    the whole sequence first (:func:`resolved_orientations`; turns up to this many deg/s at ``fps``).
    workers: worker processes (see the module docstring; 0 or 1: this process alone); the output is the
    same whatever the number.
    """
    from models.threads import one_blas_thread_now

    with one_blas_thread_now():
        return _run_sequence(est, seq, out, chunk, seed, fps, smooth, progress, on_frame, orientations,
                             max_turn_deg_s, int(workers))


def _run_sequence(est, seq, out, chunk, seed, fps, smooth, progress, on_frame, orientations, max_turn_deg_s,
                  workers) -> SequenceOutput:
    from tqdm.auto import tqdm

    out = Path(out)
    chunk = int(chunk)
    if chunk < 1:
        raise SequenceError(f"chunk size must be >= 1, got {chunk}")
    est.reset()
    max_turn = 0.0 if orientations is not None else float(max_turn_deg_s)
    run = _Run(est, seq, out, chunk, _fingerprint(seq, est, chunk, seed, orientations is not None, max_turn),
               on_frame)
    need = run.needed()
    t_wall = perf_counter()
    carved: dict = {}                       # the pre-pass's hulls, carved once
    pool = _Pool.start(est, seq, seed, workers) if run.todo else None
    run.pool = pool
    n_run = 0
    n_done = sum(len(_chunk_range(k, chunk, len(seq))) for k in run.done)
    bar = None
    computed = -2
    try:
        turned = resolved_orientations(est, seq, fps, max_turn, progress, keep=carved, keep_only=set(need),
                                       pool=pool) if max_turn > 0 and run.todo and len(seq) > 1 else {}

        def orientation(n):
            return orientations[n] if orientations is not None else turned.get(n)

        bar = tqdm(total=len(seq), initial=n_done, unit="frame", desc="pose", disable=None if progress else True)
        stream, streamed = None, 0              # need[:streamed] were handed to the workers
        for k, i in enumerate(need):
            if pool is not None and k == streamed:
                # the warm-up's frames on the mean body, then (once the subject's body is known) the rest on it
                subject = None if est.subject_coeffs is None else np.asarray(est.subject_coeffs, dtype=np.float64)
                streamed = len(need) if subject is not None else k + est.warm_up_left()
                stream = pool.ordered(_worker_frame, [(j, subject, carved.pop(j, None), orientation(seq.frames[j]))
                                                      for j in need[k:streamed]])
            if i != computed + 1:
                est.set_track(_stored_params(out, run, i - 1, chunk))
            computed = i
            n = seq.frames[i]
            if pool is not None:
                res, masks = next(stream)
                res = est.complete(res)         # in frame order: the track, the shape stage, the subject
            else:
                res, masks = _pose_frame(est, seq, i, seed, carved.pop(i, None), orientation(n))
            n_run += 1
            in_todo = run.in_todo(i)
            run.accept(i, res, masks)
            if in_todo:
                bar.update(1)
            run.flush_chunks()
        run.end_warm_up()
    finally:
        if bar is not None:
            bar.close()
        if pool is not None:
            pool.close()
    wall = perf_counter() - t_wall
    if run.todo:
        raise SequenceError(f"{out}: chunks {run.todo} were not finished")
    used = pool.workers if pool is not None else 1
    return _finish(est, seq, out, -(-len(seq) // chunk), run.subject, fps, smooth, n_run, wall,
                   {"max_turn_deg_s": max_turn, "frames_turned_round_now": sorted(turned)}, used)


def _finish(est, seq, out, n_chunks, subject, fps, smooth, n_run, wall, yaw: dict | None = None,
            workers: int = 1) -> SequenceOutput:
    from models.pose.bvh_export import write_bvh
    from models.pose.smoothing import jitter, smooth_motion

    parts = []
    for k in range(n_chunks):
        parts.append(_read_chunk(out, k))
    arrays = {a: np.concatenate([p[a] for p in parts]) for a in ARRAYS}
    heads, tails = est.prior.skeleton(subject)
    arrays.update(rest_heads=heads, rest_tails=tails, timing_names=np.array(TIMING_NAMES),
                  subject_coeffs=np.asarray(subject if subject is not None else [], dtype=np.float64),
                  cameras=np.array([c.name for c in seq.cameras]), fps=np.float64(fps))
    summary = {
        "frames": len(seq), "first_frame": int(seq.frames[0]), "last_frame": int(seq.frames[-1]),
        "layout": seq.layout, "cameras": [c.name for c in seq.cameras], "fps": float(fps),
        "models": {k: {"name": v.get("name"), "version": v.get("version")} for k, v in est.cards.items()},
        "subject_coeffs": None if subject is None else np.round(np.asarray(subject), 6).tolist(),
        "subject": est.subject_body(),
        "timings_mean_s": {n: round(float(v), 6) for n, v in zip(TIMING_NAMES, arrays["timings"].mean(0),
                                                                  strict=True)},
        "frames_per_s": round(len(seq) / float(arrays["timings"][:, -1].sum()), 3),
        "frames_run_now": n_run, "wall_s_now": round(wall, 3),
        "frames_per_s_wall_now": round(n_run / wall, 3) if n_run and wall > 0 else None, "workers": workers,
        "jitter_m_per_s2": round(jitter(arrays["joints"], fps), 6),
        "jitter_note": "mean |x[t+1] - 2 x[t] + x[t-1]| over joints and frames, times fps^2",
        "yaw_flips": yaw or {},
        "frames_upside_down": [int(f) for f in arrays["frames"][arrays["turned"].astype(bool)]],
    }
    bvh = write_bvh(out / "motion.bvh", heads, tails, arrays["rotations"], arrays["fit_root"], fps)
    bvh_s = None
    if smooth is not None:
        R, r, J = smooth_motion(heads, tails, arrays["rotations"], arrays["fit_root"], *smooth)
        arrays.update(rotations_smoothed=R, fit_root_smoothed=r, joints_smoothed=J)
        bvh_s = write_bvh(out / "motion_smoothed.bvh", heads, tails, R, r, fps)
        summary["smoothing"] = {"filter": "savitzky-golay (zero-phase), quaternions + root", "window": smooth[0],
                                "order": smooth[1], "jitter_m_per_s2": round(jitter(J, fps), 6)}
    npz = write_bytes_atomic(out / "pose.npz", _npz_bytes(arrays))
    summary["outputs"] = {"npz": npz.name, "bvh": bvh.name, "bvh_smoothed": bvh_s.name if bvh_s else None,
                          "frames": "frames/frame_<n>.json"}
    write_json_atomic(out / "sequence.json", summary)
    return SequenceOutput(out, npz, bvh, summary, bvh_s)
