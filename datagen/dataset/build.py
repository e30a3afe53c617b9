"""Plan a dataset into tasks and run them locally (spawned processes) or on Dask; resume by checksum.

A task is (subject, sequence, frame range) and writes one shard. Everything random in a task comes from
``task_rng(seed, key)`` (a SeedSequence over the dataset seed and a hash of the key) and the subject's
shape from ``subject_coefficients(seed, subject)``, so any task gives the same bytes on any machine, in
any order, on any backend. Workers keep one Blender scene per subject (rebuilt on a subject change) and
are recycled after ``jobs.tasks_per_worker`` tasks (Blender grows when one process renders many scenes).

Motions stay inside the capture volume: each frame's root x, y is wrapped into [-WRAP_M, WRAP_M) (a
walk leaves the area within seconds; frames are independent samples, so a jump in position between
frames is harmless and keeps every body inside the carve bounds: the default bounds leave 1 m around it).

The training world (config ``motions.mirror / yaw_* / start_spread_m``, ``camera.jitter_* / ring_*``):
each (subject, sequence) gets its own yaw, drift, start offset and rig from ``task_rng(seed,
"world:..." / "rig:...")``, applied to the retargeted motion (``datagen.mocap.transforms``) before the
wrap, so the stored root, orientation and joints (world frame) include them. A shard records what was
applied in its ``world`` attribute and its cameras in ``cameras`` (hullforge-rig/1 JSON); its stored
silhouettes are padded to the dataset's largest rig (``datagen.dataset.rigs.mask_canvas``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from datagen.dataset import manifest as mf
from datagen.dataset import rigs
from datagen.dataset.config import ConfigError, DatasetConfig, check_plan_size
from models.errors import HullforgeError
from models.offline import dataset_format as fmt
from models.store.names import UnsafeNameError, check_name, path_under

log = logging.getLogger(__name__)

WRAP_M = 1.0
#: per-process state of a worker: body model, current subject scene, motion cache, task count
_STATE: dict = {}


# ------------------------------------------------------------------------------------- seeds
def task_rng(seed: int, key: str) -> np.random.Generator:
    h = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little")
    return np.random.default_rng(np.random.SeedSequence([int(seed), 1, h]))


def subject_coefficients(body, seed: int, subject: int, bound: float) -> np.ndarray:
    """(K,) shape coefficients of one subject, uniform in [-bound sigma, +bound sigma]."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0, int(subject)]))
    return body.sample_coefficients(rng, bound=bound)


# ------------------------------------------------------------------------------------- motions
#: list_sequences results of this process by (source, fps, BVH files' path / size / mtime): listing a
#: folder retargets every file, seconds per build, and a process building several datasets (the
#: benchmark, default then full) lists the same folder once
_LISTINGS: dict = {}


def list_sequences(config: DatasetConfig, workers: int = 1) -> tuple[dict, list]:
    """name -> {"source": "builtin:<name>" | BVH path, "n_frames": resampled frame count}; and errors.

    workers > 1: retarget the BVH files in that many spawned processes (the caller's main module must
    be import-safe, as for ``build``)."""
    import copy

    src = config.resolved_motion_source()
    m = config.motions
    if src != "builtin":
        files = sorted(Path(src).expanduser().rglob("*")) if Path(src).expanduser().is_dir() else []
        key = (src, float(m.fps), tuple((str(p), st.st_size, st.st_mtime_ns) for p in files
                                        for st in [p.stat()] if p.is_file()))
        if key not in _LISTINGS:
            _LISTINGS.clear()
            _LISTINGS[key] = _list_sequences(config, src, workers)
        return copy.deepcopy(_LISTINGS[key])
    return _list_sequences(config, src)


def _list_sequences(config: DatasetConfig, src: str, workers: int = 1) -> tuple[dict, list]:
    m = config.motions
    if src == "builtin":
        from datagen.mocap.motions import BUILTIN, FAMILY, builtin_n_frames

        n = max(int(round(m.builtin_seconds * m.fps)), 2)
        return {k: {"source": f"builtin:{k}", "n_frames": builtin_n_frames(k, n), "family": FAMILY[k]}
                for k in BUILTIN}, []
    root = Path(src)
    if not root.is_dir():
        return {}, [f"{root}: expected \"builtin\" or a directory of BVH files"]
    files = [str(p) for p in sorted(root.rglob("*.bvh"))]
    jobs = max(1, min(int(workers), len(files) // 8))   # a pool pays for itself from ~16 files
    if jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as ex:
            done = [r for part in ex.map(_bvh_lengths, [files[i::jobs] for i in range(jobs)],
                                         [float(m.fps)] * jobs) for r in part]
    else:
        done = _bvh_lengths(files, float(m.fps))
    by_path = {p: (n, err) for p, n, err in done}
    errors: list = []
    out: dict = {}
    for p in files:
        n_frames, err = by_path[p]
        if err is not None:
            errors.append(err)
            continue
        path = Path(p)
        name = path.stem
        if name in out:  # same trial in two folders: qualify by the folder
            name = f"{path.parent.name}_{path.stem}"
        try:  # the name becomes part of a shard file name
            check_name("sequence name", name)
        except UnsafeNameError as exc:
            errors.append(f"{path}: {exc}")
            continue
        out[name] = {"source": str(path.relative_to(root)) if path.is_relative_to(root) else str(path),
                     "root": str(root), "n_frames": n_frames}
    return dict(sorted(out.items())), errors


def _bvh_lengths(paths: list[str], fps: float) -> list[tuple[str, int | None, str | None]]:
    """(path, frame count at ``fps``, error) per BVH file: what planning needs (a pool job; the error is
    the message of the file's BvhError or retargeting ValueError, a string so it crosses processes).
    Counted on the file retargeted onto the base body, as ``datagen.mocap.motions.motion_source`` does:
    the calibration and below-floor frames it drops depend on the skeleton."""
    from datagen.body import assets
    from datagen.body.makehuman import floor_base_body
    from datagen.mocap import bvh
    from datagen.mocap.retarget import RetargetConfig, retarget

    base = floor_base_body(assets.mpfb2_dir())
    out: list[tuple[str, int | None, str | None]] = []
    for p in paths:
        try:
            n = retarget(bvh.load_bvh(p), base.heads, base.tails, RetargetConfig(fps=fps)).n_frames
        except ValueError as exc:                 # BvhError is one
            out.append((p, None, str(exc)))
        else:
            out.append((p, int(n), None))
    return out


def load_motion(config: DatasetConfig, seq: dict, rest_heads, rest_tails):
    """The sequence retargeted onto a subject's rest skeleton: RigMotion at ``config.motions.fps``."""
    m = config.motions
    if seq["source"].startswith("builtin:"):
        from datagen.mocap.motions import make_motion

        return make_motion(seq["source"].split(":", 1)[1], seq["n_frames"], m.fps)
    from datagen.mocap.retarget import RetargetConfig, retarget

    path = Path(seq["root"]) / seq["source"]
    return retarget(_parsed_bvh(path), rest_heads, rest_tails, RetargetConfig(fps=m.fps))


#: Parsed BVH files of this worker by (path, size, mtime): every subject retargets the same trials, and the
#: parse is half a retarget (~35 of ~74 ms a trial); bounded by the bytes of their frame tables.
_BVH_CACHE: dict = {}
BVH_CACHE_BYTES = 256 * 2**20


def _parsed_bvh(path: Path):
    from datagen.mocap import bvh

    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    m = _BVH_CACHE.pop(key, None)
    if m is None:
        m = bvh.load_bvh(path)
        m.frames.flags.writeable = False        # shared by every later retarget: nothing may change it
    _BVH_CACHE[key] = m                          # most recently used last
    while len(_BVH_CACHE) > 1 and sum(v.frames.nbytes for v in _BVH_CACHE.values()) > BVH_CACHE_BYTES:
        _BVH_CACHE.pop(next(iter(_BVH_CACHE)))
    return m


# ------------------------------------------------------------------------------------- planning
def sequence_stride(config: DatasetConfig, n: int, subject: int, base_stride: int) -> tuple[int, int]:
    """(stride, first frame) of a sequence of ``n`` (capped) frames for ``subject``.

    Without ``motions.frames_per_sequence``: (base stride, 0). With it: a stride that keeps about that
    many frames whatever the trial's length, and a per-subject phase within the stride (the golden-ratio
    sequence), so different subjects see different frames of one motion.
    """
    k = config.frames_per_sequence()
    if not k:
        return base_stride, 0
    stride = max(base_stride, n // k, 1)
    phase = int(((subject * 0.6180339887498949) % 1.0) * stride) if stride > 1 else 0
    return stride, min(phase, max(n - 1, 0))


def world_params(config: DatasetConfig, subject: int, sequence: str) -> dict:
    """The yaw (deg), drift (deg/s) and start offset (m) of one (subject, sequence), from its own seed."""
    m = config.motions
    rng = task_rng(config.seed, f"world:s{subject:03d}:{sequence}")
    u = rng.uniform(size=4)  # drawn even when an option is off, so switching one on does not move the others
    return {"yaw_deg": float(u[0] * m.yaw_range_deg),
            "yaw_drift_deg_per_s": float((2 * u[1] - 1) * m.yaw_drift_deg_per_s),
            "offset_m": [float((2 * u[2] - 1) * m.start_spread_m), float((2 * u[3] - 1) * m.start_spread_m)]}


def task_cameras(config: DatasetConfig, subject: int, sequence: str, base=None) -> list:
    """The rig one (subject, sequence) is rendered with (``datagen.dataset.rigs.task_rig``)."""
    base = rigs.base_rig(config) if base is None else base
    return rigs.task_rig(config, base, task_rng(config.seed, f"rig:s{subject:03d}:{sequence}"), WRAP_M)


def place(config: DatasetConfig, motion, seq: dict, world: dict):
    """The motion mirrored (if the sequence is a mirror copy), turned and moved as ``world`` says."""
    from datagen.mocap.transforms import mirror_motion, place_motion

    if seq.get("mirror"):
        motion = mirror_motion(motion)
    yaw = np.radians(world["yaw_deg"])
    if world["yaw_drift_deg_per_s"]:
        t = np.arange(len(motion.rotations)) / float(config.motions.fps)
        yaw = yaw + np.radians(world["yaw_drift_deg_per_s"]) * t
    if not np.any(yaw) and not any(world["offset_m"]):
        return motion
    return place_motion(motion, yaw=yaw, offset=world["offset_m"])


def plan(config: DatasetConfig, workers: int = 1) -> tuple[list[dict], dict, dict, list]:
    """(tasks, split, sequences, errors). Tasks in subject-major order (workers reuse their scene);
    ``workers``: processes that list the BVH files (``list_sequences``)."""
    seqs, errors = list_sequences(config, workers)
    if not seqs:
        raise ConfigError(config.source_path or "<dict>", "motions.source", "a folder with usable BVH files, "
                          f"'builtin' or 'auto' ({len(errors)} errors: {errors[:3]})",
                          config.resolved_motion_source())
    families = {q: v["family"] for q, v in seqs.items() if "family" in v}
    seq_split = mf.split_sequences(list(seqs), config.motions.sequence_split, config.seed,
                                   families=families if len(families) == len(seqs) else None)
    m = config.motions
    if m.mirror:  # a mirror copy stays in its source's split: held-out motions never leak into train
        for q in list(seqs):
            name = f"{q}_mirror"
            if name in seqs:
                continue
            seqs[name] = {**seqs[q], "mirror": True, "mirror_of": q}
            seq_split[name] = seq_split[q]
        seqs = dict(sorted(seqs.items()))
    base_stride = config.frame_stride()
    split = {k: {"subjects": [s for s in range(config.subjects.count) if config.subject_split(s) == k],
                 "sequences": sorted(q for q, v in seq_split.items() if v == k)} for k in ("train", "val", "test")}
    tasks = []
    for s in range(config.subjects.count):
        sp = config.subject_split(s)
        for q in split[sp]["sequences"]:
            n = seqs[q]["n_frames"]
            if m.max_frames_per_sequence:
                n = min(n, m.max_frames_per_sequence)
            stride, phase = sequence_stride(config, n, s, base_stride)
            idx = list(range(phase, n, stride))
            for a in range(0, len(idx), m.frames_per_task):
                chunk = idx[a:a + m.frames_per_task]
                start, stop = chunk[0], chunk[-1] + 1
                key = f"s{s:03d}_{q}_f{start:04d}-{stop:04d}"
                tasks.append({"key": key, "split": sp, "subject": s, "sequence": q, "start": start,
                              "stop": stop, "stride": stride, "file": fmt.shard_file(key),
                              "sha256": None, "n_frames": len(chunk), "n_voxels": None, "bytes": None})
                check_plan_size(config, len(tasks))
    for q in seqs:
        seqs[q]["split"] = seq_split[q]
    return tasks, split, seqs, errors


# ------------------------------------------------------------------------------------- one task
def _refuse_foreign_files(folder: Path) -> None:
    """A folder that no build has used (no manifest, no ``shards/``: a build makes that first) must be empty
    but for the lock: ``--out`` pointed at a folder of one's own would have its ``rig.json`` or
    ``dataset.h5`` replaced. (A dataset whose manifest was deleted to rebuild it keeps its ``shards/``.)"""
    from models.offline.folder_lock import LOCK_NAME

    if (folder / fmt.SHARD_DIR).is_dir():
        return
    for p in sorted(folder.iterdir()):
        if p.name != LOCK_NAME and not (p.name.startswith(".") and p.name.endswith(".tmp")):
            raise fmt.DatasetError(f"{folder}: not a dataset folder (no {fmt.MANIFEST}, no {fmt.SHARD_DIR}/) and not "
                                   f"empty ({p.name}); building would replace files in it: choose a new or empty --out")


def _cameras(config: DatasetConfig):
    """The base rig (rig.json). A real rig keeps its cameras' own sizes, mixed ones included."""
    return rigs.base_rig(config)


def _clean_bpy_path() -> None:
    """Drop Blender's script folders from sys.path before this process first imports bpy.

    A process that imported bpy has ``.../bpy/4.5/scripts/modules`` on sys.path, and spawned children
    (Dask's LocalCluster workers) inherit that path; there ``import bpy`` finds the scripts' own ``bpy``
    package, which needs ``_bpy``, and fails. bpy adds the folders itself when it is really imported.
    """
    if "bpy" not in sys.modules:
        sys.path[:] = [p for p in sys.path if not (f"{os.sep}bpy{os.sep}" in p and f"{os.sep}scripts" in p)]


def _exit_with_parent(parent_pid: int, local: bool = False, poll_s: float = 1.0) -> None:
    """In a worker process: exit as soon as the build process that started it is gone.

    Why: pool workers outlive a SIGKILLed parent, finish their task and write
    shards nobody records, then idle holding their memory. A daemon thread polls ``os.getppid()``
    (reparenting changes it) rather than ``PR_SET_PDEATHSIG``, which fires when the *thread* that forked
    the worker exits and so can kill healthy workers of a thread-spawning executor.
    """
    if _STATE.get("watchdog") or os.getpid() == parent_pid:
        return  # already watching, or in the build process itself (one worker)
    if os.getppid() != parent_pid:
        if local:  # a local worker whose build died before the worker started
            os._exit(3)
        return  # a remote (Dask) worker: its parent is not the build

    def watch():
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent_pid:
                os._exit(3)

    threading.Thread(target=watch, name="hullforge-exit-with-parent", daemon=True).start()
    _STATE["watchdog"] = True


def _worker_init(parent_pid: int) -> None:
    """Pool initializer: every worker watches its parent from start-up (idle workers too)."""
    _exit_with_parent(parent_pid, local=True)


def run_task(task: dict, ctx: dict) -> dict:
    """Generate one shard. ctx: config, body_model (path), sequences, out (folder, or None to return
    the bytes instead of writing them: remote workers need no shared filesystem). Returns the manifest
    fields + "timings" (seconds per stage, summed over frames; "setup": imports, scene, motion and rig
    of the task) [+ "data"]."""
    t_setup = time.perf_counter()
    if ctx.get("parent_pid"):
        _exit_with_parent(int(ctx["parent_pid"]))
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    _clean_bpy_path()
    from datagen.dataset.shards import shard_bytes
    from datagen.frame.pipeline import SubjectScene, process_frame
    from models.body.model import load_body_model

    config: DatasetConfig = ctx["config"]
    if _STATE.get("body_path") != ctx["body_model"]:
        watching = _STATE.get("watchdog")
        _STATE.clear()
        _STATE.update(watchdog=watching, body_path=ctx["body_model"], body=load_body_model(ctx["body_model"]),
                      motions={})
    body = _STATE["body"]
    s = int(task["subject"])
    if _STATE.get("subject") != (s, config.sha256()):
        if "scene" in _STATE:
            _STATE.pop("scene").close()
        coeffs = subject_coefficients(body, config.seed, s, config.subjects.shape_bound)
        _STATE["base_rig"] = _cameras(config)
        _STATE["scene"] = SubjectScene(body, coeffs, _STATE["base_rig"], config.renderer, threads=1)
        _STATE["subject"] = (s, config.sha256())
        _STATE["motions"] = {}
    scene = _STATE["scene"]
    q = task["sequence"]
    seq = ctx["sequences"][q]
    src = (seq["source"], seq.get("root"))  # a mirror copy reuses its source's retargeted motion
    if src not in _STATE["motions"]:
        _STATE["motions"] = {src: load_motion(config, seq, scene.rest_heads, scene.rest_tails)}
    world = world_params(config, s, q)
    motion = place(config, _STATE["motions"][src], seq, world)
    cams = task_cameras(config, s, q, _STATE["base_rig"])
    scene.cameras = cams
    canvas = rigs.mask_canvas(config, _STATE["base_rig"]) if config.store_silhouettes else None
    rng = task_rng(config.seed, task["key"])
    frames, timings = [], {"setup": time.perf_counter() - t_setup}  # scene, motion, rig: once per task
    for f in range(task["start"], task["stop"], task["stride"]):
        root = motion.root_position[f].copy()
        root[:2] = (root[:2] + WRAP_M) % (2 * WRAP_M) - WRAP_M
        fr = process_frame(scene, f, motion.rotations[f], root, rng, config.noise, config.carve,
                           config.descriptors, keep_masks=config.store_silhouettes, shape_contexts=False)
        if canvas is not None and fr.masks is not None:
            fr.masks = rigs.pad_masks(fr.masks, canvas)
        frames.append(fr)
        for k, v in fr.timings.items():
            timings[k] = timings.get(k, 0.0) + v
    meta = {"key": task["key"], "subject": s, "sequence": q, "split": task["split"], "seed": config.seed,
            "config_sha256": config.sha256(), "cameras": rigs.rig_json(cams),
            "world": json.dumps({**world, "mirror": bool(seq.get("mirror", False))}, sort_keys=True)}
    t0 = time.perf_counter()
    data = shard_bytes(frames, meta, config.carve.voxel_size, config.store_silhouettes,
                       descriptors=config.descriptors.to_dict())
    out = {"key": task["key"], **fmt.shard_entry(data)}
    if ctx.get("out") is None:
        out["data"] = data
    else:
        fmt.write_shard(ctx["out"], task["file"], data)
    timings["write"] = time.perf_counter() - t0
    out["timings"] = timings
    out["pid"] = os.getpid()
    _STATE["n_tasks"] = _STATE.get("n_tasks", 0) + 1
    return out


# ------------------------------------------------------------------------------------- executors
#: frames a task group stops growing at: a retarget shared by a few shards, groups small enough to balance
GROUP_FRAMES = 50


def task_groups(pending: list[dict], seqs: dict, limit: int) -> list[list[dict]]:
    """Consecutive tasks of one subject and one source motion (a sequence and its mirror copy), up to
    ``GROUP_FRAMES`` frames and at most ``limit`` tasks per group: one worker runs a group, so it
    retargets the motion once for all of them (default config: a sequence's 3 frames and its mirror's)."""
    groups: list[list[dict]] = []
    last, frames = None, 0
    for t in pending:
        seq = seqs[t["sequence"]]
        key = (t["subject"], seq.get("mirror_of", t["sequence"]))
        if groups and key == last and len(groups[-1]) < limit and frames < GROUP_FRAMES:
            groups[-1].append(t)
            frames += t["n_frames"]
        else:
            groups.append([t])
            frames = t["n_frames"]
        last = key
    return groups


def run_tasks(group: list[dict], ctx: dict) -> list[dict]:
    """:func:`run_task` over one group, in order."""
    return [run_task(t, ctx) for t in group]


def _run_local(groups, ctx, workers: int, per_worker: int):
    """Yield results as groups finish, from ``workers`` spawned processes, each replaced after about
    ``per_worker`` tasks (Blender grows when one process renders many scenes).

    One single-process executor per worker slot, replaced on its own when it has done its share, so no
    worker waits for the others at a recycle. (Not ``ProcessPoolExecutor(max_tasks_per_child=...)``:
    on Python 3.11-3.13 it can stop spawning replacements and hang, CPython gh-115634.)
    """
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    if workers <= 1:  # in this process: no start-up, the scene stays built
        for g in groups:
            yield from run_tasks(g, ctx)
        return
    mean = sum(len(g) for g in groups) / max(len(groups), 1)
    per_child = max(1, round(per_worker / mean))
    spawn = mp.get_context("spawn")

    def new_pool():
        return ProcessPoolExecutor(1, mp_context=spawn, initializer=_worker_init, initargs=(os.getpid(),))

    todo = iter(groups)
    slots = [{"pool": new_pool(), "done": 0} for _ in range(min(workers, len(groups)))]
    running = {}
    try:
        for s in slots:
            g = next(todo, None)
            if g is not None:
                running[s["pool"].submit(run_tasks, g, ctx)] = s
        while running:
            done, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in done:
                s = running.pop(fut)
                yield from fut.result()
                s["done"] += 1
                g = next(todo, None)
                if g is None:
                    continue
                if s["done"] >= per_child:  # recycle this worker only
                    s["pool"].shutdown(wait=True)
                    s["pool"], s["done"] = new_pool(), 0
                running[s["pool"].submit(run_tasks, g, ctx)] = s
    finally:
        for s in slots:
            s["pool"].shutdown(wait=True, cancel_futures=True)


def _run_dask(groups, ctx, scheduler: str | None, workers: int):
    """Yield results from a Dask cluster (``scheduler`` address) or a LocalCluster of ``workers``.

    Workers must run one thread each (bpy holds one global scene per process) and have the repository
    installed, the body model at ``ctx['body_model']`` and the motion files at the same paths; shard
    bytes come back to the client, so only the client needs the output folder.
    """
    from distributed import as_completed

    from models.offline.cluster import dask_client

    with dask_client(scheduler, workers) as client:
        rctx = client.scatter(dict(ctx, out=None), broadcast=True)
        futs = client.map(run_tasks, groups, ctx=rctx, pure=False, key=[f"hf-{g[0]['key']}" for g in groups])
        for fut in as_completed(futs):
            yield from fut.result()
            fut.release()


# ------------------------------------------------------------------------------------- build
def ensure_body_model(config: DatasetConfig) -> Path:
    """The body model folder (config.body_model or the latest artifact); built first when missing."""
    from models.body.model import find_body_model

    if config.body_model:
        return find_body_model(Path(config.body_model).parent.parent, Path(config.body_model).name) \
            if Path(config.body_model).is_dir() else Path(config.body_model)
    try:
        return find_body_model()
    except FileNotFoundError:
        from datagen.body.build import build_and_save

        log.warning("no body model artifact: building it first (hullforge body build)")
        return build_and_save()


def build(config: DatasetConfig, out: str | Path | None = None, backend: str = "local",
          scheduler: str | None = None, workers: int | None = None, progress: bool = True,
          max_tasks: int | None = None) -> dict:
    """Build (or resume) the dataset in ``out`` (default ``data/<name>``). Returns a summary dict.

    max_tasks: build at most this many of the missing shards (the first in plan order); the rest stay
    missing and a later build makes them."""
    if max_tasks is not None and max_tasks < 1:
        raise HullforgeError(f"--max-tasks: expected a number of shards >= 1, found {max_tasks}")
    from models.offline.folder_lock import folder_lock

    try:  # the name goes into the manifest (readers refuse an unsafe one) and names the default folder
        name = check_name("dataset name", config.name)
        folder = Path(out) if out else path_under("data", name)
    except UnsafeNameError as exc:
        raise ConfigError(config.source_path or "<dict>", "name", f"a safe name ({exc})") from None
    folder.mkdir(parents=True, exist_ok=True)
    # One build per folder: the read-check-write of the manifest, the stray clean-up and every shard
    # write happen under the lock, so two builds never mix (the second refuses, naming the first).
    with folder_lock(folder, f"hullforge datasets build {config.dataset_id}"):
        return _build_locked(config, folder, backend, scheduler, workers, progress, max_tasks)


def _build_locked(config: DatasetConfig, folder: Path, backend: str, scheduler: str | None,
                  workers: int | None, progress: bool, max_tasks: int | None = None) -> dict:
    from models.body.model import load_body_model
    from models.hull.camera import save_rig

    t_start = time.perf_counter()
    _prepare_folder(folder)
    body_path = ensure_body_model(config)
    body = load_body_model(body_path)
    tasks, split, seqs, errors = plan(config, workers or config.jobs.workers)
    for e in errors:
        log.warning("motion skipped: %s", e)
    old = mf.read_manifest(folder)
    _check_resumable(folder, config, old, body.card)
    manifest = mf.new_manifest(config, body.card, split, tasks, seqs)
    save_rig(folder / mf.RIG, _cameras(config))
    pending = _pending(folder, tasks, old)
    mf.write_manifest(folder, manifest)
    if max_tasks is not None:
        pending = pending[:max_tasks]
    ctx = {"config": config, "body_model": str(body_path), "sequences": seqs, "out": str(folder),
           "parent_pid": os.getpid()}
    t_run = time.perf_counter()
    stage = _run_pending(config, folder, manifest, pending, ctx, backend, scheduler,
                         workers or config.jobs.workers, progress)
    run_s = time.perf_counter() - t_run
    manifest["complete"] = all(t["sha256"] for t in tasks)
    mf.write_manifest(folder, manifest)
    t_merge = time.perf_counter()
    mf.build_merged(folder, manifest)
    merge_s = time.perf_counter() - t_merge
    done = sum(t["n_frames"] for t in pending)
    return {"folder": str(folder), "id": config.dataset_id, "tasks": len(tasks), "generated": len(pending),
            "skipped": len(tasks) - len(pending), "frames": sum(t["n_frames"] for t in tasks),
            "frames_generated": done, "seconds": round(time.perf_counter() - t_start, 2),
            "frames_per_second": round(done / run_s, 3) if done and run_s > 0 else None,
            "plan_seconds": round(t_run - t_start, 2), "run_seconds": round(run_s, 2),
            "merge_seconds": round(merge_s, 2),
            "stage_seconds_per_frame": {k: round(v / done, 4) for k, v in stage.items()} if done else {},
            "split_frames": {k: sum(t["n_frames"] for t in tasks if t["split"] == k) for k in split}}


def _prepare_folder(folder: Path) -> None:
    """A folder no build has used must be empty; temp files of a killed run go (no other build can be
    writing: the caller holds the lock)."""
    if not (folder / fmt.MANIFEST).exists():
        _refuse_foreign_files(folder)
    (folder / fmt.SHARD_DIR).mkdir(parents=True, exist_ok=True)
    for stray in (folder / fmt.SHARD_DIR).glob(".*.tmp"):
        stray.unlink()


def _check_resumable(folder: Path, config: DatasetConfig, old: dict | None, body_card: dict) -> None:
    """Resuming must neither mix two configs' shards nor two body models'."""
    if old is not None and old.get("config_sha256") != config.sha256():
        raise fmt.DatasetError(f"{folder}: holds dataset {old.get('id')}, not {config.dataset_id} (config changed); "
                               "choose another --out or delete the folder")
    old_body = (old or {}).get("versions", {}).get("body_model_sha256")
    if old_body and old_body != body_card.get("sha256"):
        raise fmt.DatasetError(f"{folder}: its shards were made with body model {old_body[:12]}, the current one is "
                               f"{str(body_card.get('sha256'))[:12]}; resuming would mix bodies. Choose another "
                               "--out, delete the folder, or set body_model in the config to the old artifact")


def _pending(folder: Path, tasks: list[dict], old: dict | None) -> list[dict]:
    """The tasks to (re)build: every one whose shard the old manifest does not vouch for byte for byte.
    A verified shard's task takes the old entry's checksum and counts."""
    known = {t["key"]: t for t in (old or {}).get("tasks", [])}
    pending = []
    for t in tasks:
        prev = known.get(t["key"])
        try:
            if not (prev and prev.get("sha256")):
                raise fmt.ShardError(folder / t["file"], "not built")
            fmt.verify_shard(folder, {**t, "sha256": prev["sha256"], "bytes": prev.get("bytes")})
            t.update({k: prev[k] for k in ("sha256", "n_frames", "n_voxels", "bytes")})
        except fmt.ShardError as exc:
            if prev and prev.get("sha256"):
                log.info("regenerating %s", exc)
            pending.append(t)
    return pending


def _run_pending(config: DatasetConfig, folder: Path, manifest: dict, pending: list[dict], ctx: dict,
                 backend: str, scheduler: str | None, workers: int, progress: bool) -> dict:
    """Run the pending tasks, writing each shard and the manifest as results arrive; the stage seconds."""
    from tqdm import tqdm

    by_key = {t["key"]: t for t in manifest["tasks"]}
    stage: dict = {}
    # quiet off a terminal or with the CLI's -q, like every other bar (models.progress)
    quiet = not progress or not sys.stderr.isatty() or logging.getLogger().getEffectiveLevel() > logging.WARNING
    bar = tqdm(total=sum(t["n_frames"] for t in pending), unit="frame", disable=quiet, smoothing=0.05,
               desc=f"{config.name} ({len(pending)}/{len(manifest['tasks'])} shards)")
    if pending:
        groups = task_groups(pending, ctx["sequences"], config.jobs.tasks_per_worker)
        results = _run_dask(groups, ctx, scheduler, workers) if backend == "dask" else \
            _run_local(groups, ctx, workers, config.jobs.tasks_per_worker)
        for r in results:
            t = by_key[r["key"]]
            if "data" in r:
                fmt.write_shard(folder, t["file"], r["data"], sha256=r["sha256"])
            t.update({k: r[k] for k in ("sha256", "n_frames", "n_voxels", "bytes")})
            for k, v in r["timings"].items():
                stage[k] = stage.get(k, 0.0) + v
            mf.write_manifest(folder, manifest)
            bar.update(r["n_frames"])
    bar.close()
    return stage
