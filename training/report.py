"""Markdown training report with PNGs under ``reports/<dataset name>/``, the paper's numbers beside ours.

Every file is written atomically (temp + ``os.replace``), so a reader never sees half a report; the
Markdown is written last, after the figures it links. The default folder comes from :func:`report_dir`,
which never leaves ``reports/`` whatever the dataset calls itself (a dataset named ``..`` once made
``train`` overwrite the checkout's README).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.body.parts import PARTS
from models.errors import HullforgeError
from models.store.files import write_bytes_atomic, write_json_atomic
from models.store.names import UnsafeNameError, check_name, path_under
from training import evaluate as ev

__all__ = ["write_report", "report_dir", "PAPER_PART_ACCURACY", "PAPER_TABLE1"]

#: The paper: synthetic walking, 200 test frames, classifiers trained on 100 frames.
PAPER_PART_ACCURACY = {"rf": 55.05, "svm": 54.633}
#: Table 1, orientation error (deg) about X / Y / Z: (model, test sequence) -> (x, y, z).
PAPER_TABLE1 = {
    ("linear", "S1 jog"): (15.52, 11.64, 26.72), ("rvm", "S1 jog"): (15.03, 12.65, 26.72),
    ("linear", "S2 jog"): (6.0, 8.32, 21.94), ("rvm", "S2 jog"): (5.34, 6.34, 19.04),
    ("linear", "S3 jog"): (8.95, 14.64, 22.74), ("rvm", "S3 jog"): (8.8, 13.8, 17.98),
    ("linear", "S2 box"): (10.67, 17.75, 14.90), ("rvm", "S2 box"): (6.28, 7.55, 13.59),
}
MAX_ORIENTATION_PLOTS = 12
_LABEL = {"rf": "random forest", "svm": "linear SVM one-vs-rest (IRLS-calibrated)", "rvm": "non-linear (RVM)",
          "linear": "linear (ridge)"}


def report_dir(dataset_name: str, base="reports") -> Path:
    """``base/<dataset_name>``, refused (``ValueError``) unless the name is a safe single path component
    and the folder stays under ``base`` (symlinks included)."""
    try:
        return path_under(base, check_name("dataset name (report folder)", dataset_name))
    except UnsafeNameError as exc:
        raise HullforgeError(f"report folder: {exc}; pass --report to choose one") from None


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def write_report(results: dict, out_dir) -> Path:
    """Write ``README.md``, ``results.json`` and PNGs to ``out_dir``; return the Markdown path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = results["dataset"]
    lines = [f"# Training report: {d['name']}", "",
             f"Dataset `{d['id']}` (manifest sha256 `{d['manifest_sha256'][:16]}...`), frames: "
             + ", ".join(f"{s} {n}" for s, n in d["frames"].items())
             + f". Classifiers trained on {d.get('train_voxels', 0)} voxels "
             f"({d.get('train_voxels_per_frame')} sampled voxels per frame); the paper trained on 100 frames.",
             "Held-out splits are new subjects *and* new sequences (docs/dataset_format.md).", ""]
    models = results["models"]
    ev_all = results.get("eval", {})
    held = results.get("held", {})

    parts = [m for m in ("rf", "svm") if m in models]
    if parts:
        lines += ["## Part classification (per voxel)", "",
                  "| model | val accuracy | test accuracy | test mean per-part | paper | fit (s) | train voxels |",
                  "|---|---|---|---|---|---|---|"]
        for m in parts:
            mt = models[m]["metrics"]
            va = mt.get("val", {}).get("accuracy")
            te = mt.get("test", {})
            lines.append(f"| {_LABEL[m]} | {_pct(va)} | {_pct(te.get('accuracy'))} | "
                         f"{_pct(te.get('mean_part_accuracy'))} | {PAPER_PART_ACCURACY[m]:.2f} % | "
                         f"{models[m]['fit_seconds']:.1f} | {mt.get('train_voxels')} |")
        lines.append("")
        for m in parts:
            pm = ev_all.get(m, {}).get("test")
            if not pm:
                continue
            png = ev.plot_confusion(pm["confusion"], out / f"confusion_{m}.png",
                                    f"{_LABEL[m]}: test confusion (accuracy {_pct(pm['accuracy'])})")
            lines += [f"![{m} confusion]({png.name})", ""]
        ctx = models.get("rf", {}).get("metrics", {}).get("context")
        if ctx:
            small = [p for p in PARTS if "Wrist" in p or "Hand" in p or "Elbow" in p]
            lines += ["The forest's context stage (`training.context`), every sampled voxel of each frame "
                      "(stored descriptors, the true yaw):", "",
                      "| split, stage | accuracy | mean per-part | " + " | ".join(small) + " |",
                      "|---|---|---|" + "---|" * len(small)]
            for split, sc in ctx.items():
                for stage in ("first", "context"):
                    r = sc[stage]
                    lines.append(f"| {split}, {'first stage' if stage == 'first' else 'with the context stage'} | "
                                 f"{_pct(r['accuracy'])} | {_pct(r['mean_recall'])} | "
                                 + " | ".join(_pct(r["recall"][p]) for p in small) + " |")
            lines.append("")
        cols = [(m, s) for m in parts for s in ("val", "test")]
        lines += ["Per-part accuracy (recall), val and test (the first stage):", "",
                  "| part | " + " | ".join(f"{m} {s}" for m, s in cols) + " |", "|---|" + "---|" * len(cols)]
        for p in PARTS:
            row = [_pct((ev_all.get(m, {}).get(s) or {}).get("per_part", {}).get(p)) for m, s in cols]
            lines.append(f"| {p} | " + " | ".join(row) + " |")
        lines.append("")

    ori = [m for m in ("linear", "rvm") if m in models]
    if ori:
        lines += ["## Orientation error (degrees, mean absolute wrapped difference)", "",
                  "Ours, per held-out test sequence:", "",
                  "| model, test sequence | X | Y | Z | frames |", "|---|---|---|---|---|"]
        for m in ori:
            for seq, mm in (ev_all.get(m, {}).get("test") or {}).get("by_sequence", {}).items():
                lines.append(f"| {_LABEL[m]}, {seq} | {mm['error_deg_x']:.2f} | {mm['error_deg_y']:.2f} | "
                             f"{mm['error_deg_z']:.2f} | {mm['n_frames']} |")
            t = models[m]["metrics"].get("test")
            if t:
                lines.append(f"| **{_LABEL[m]}, all test** | **{t['error_deg_x']:.2f}** | **{t['error_deg_y']:.2f}** "
                             f"| **{t['error_deg_z']:.2f}** | {t['n_frames']} |")
        lines += ["", "The paper's Table 1 (RVM trained on synthetic S2 jog + box, HumanEva-I):", "",
                  "| model, test sequence | X | Y | Z |", "|---|---|---|---|"]
        for (m, seq), (x, y, z) in PAPER_TABLE1.items():
            lines.append(f"| {_LABEL[m]}, {seq} | {x} | {y} | {z} |")
        lines.append("")
        rvm = models.get("rvm", {}).get("metrics", {})
        nrv = rvm.get("n_relevance_vectors")
        if nrv is not None:
            rows = rvm.get("train_rows")
            of = (f"{rows} training rows ({100 * nrv / rows:.1f} %; {rvm['train_frames']} frames)" if rows
                  else f"{rvm['train_frames']} training frames")
            solver = rvm.get("solver") or {}
            how = ""
            if "steps" in solver:
                how = (f", converged in {solver['steps']} steps" if solver.get("converged")
                       else f", stopped at max_iter ({solver['steps']} steps) without converging")
            lines += [f"RVM relevance vectors kept: {nrv} of {of}{how}.", ""]
        test = held.get("test")
        if test is not None:
            keys = np.array([f"s{int(s)} {q}" for s, q in zip(test["subject"], test["sequence"], strict=True)])
            seqs = sorted(set(keys))
            if len(seqs) > MAX_ORIENTATION_PLOTS:
                lines += [f"(Plots for the first {MAX_ORIENTATION_PLOTS} of {len(seqs)} test sequences.)", ""]
            for k in seqs[:MAX_ORIENTATION_PLOTS]:
                sel = keys == k
                preds = {m: ev_all[m]["test"]["pred"][sel] for m in ori if "test" in ev_all.get(m, {})}
                png = ev.plot_orientation(test["frame"][sel], test["orientation"][sel], preds,
                                          out / f"orientation_{_safe(k)}.png", f"root orientation, test {k}")
                lines += [f"![orientation {k}]({png.name})", ""]

    lines += ["## Models", "", "| artifact | fit (s) | path |", "|---|---|---|"]
    for m, r in models.items():
        lines.append(f"| {m} | {r['fit_seconds']:.1f} | `{r['artifact']}` |")
    lines.append("")
    write_json_atomic(out / "results.json", {"dataset": d, "models": {m: {k: r[k] for k in ("artifact", "fit_seconds",
                                                                                       "metrics")}
                                                                     for m, r in models.items()}})
    md = out / "README.md"
    write_bytes_atomic(md, "\n".join(lines).encode("utf-8"))
    return md


def _pct(v) -> str:
    return "-" if v is None or v != v else f"{100 * v:.1f} %"
