"""Issue 9's "done when" figures, before and now, from the reports that measured them -> one JSON.

    python -m bench.targets --cmu reports/default_rf3 --fresh FRESH_CLONE/reports/default \
        --real reports/lkB_rf3 --out bench/results/generalize.json

``--cmu`` / ``--fresh``: ``hullforge evaluate`` report folders (their ``pose.json``) on the CMU default and
on a fresh clone's default (built-in motions); ``--real``: a ``hullforge plausibility`` folder (its
``plausibility.json``) on the real capture. "Before" is the figure the issue (or the first round of work
on it, README "round 1") measured; every "now" is read from the files, and each target says whether it is
met and by how much it is missed. Why a script and not a benchmark: the evaluations take minutes each and
are the README's commands; this only gathers them so the JSON and the README cannot disagree.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from datetime import UTC, datetime
from pathlib import Path

#: Each target's "before" (units as its "now").
BEFORE = {
    "cmu_parts_stored": 69.4, "cmu_parts_pipeline_pred": 64.1, "cmu_orientation_x": 8.6, "cmu_orientation_y": 4.0,
    "cmu_orientation_z": 18.5, "cmu_joints_pred": 106.5, "fresh_orientation_z": 104.0, "fresh_joints_pred": 166.0,
    "real_subset_agreement_mm": 145.0, "real_inside_hull_pct": 65.0,
}
BEFORE_SOURCE = ("CMU default and real capture: README 'round 1' (the models before issue 9: the same test split; "
                 "the same plausibility checks, whose subsets the issue's own figures, 80 mm and 71 %, did not "
                 "name); fresh clone: the issue's figure (166-177 mm: the lower end)")


def _read(folder: Path | None, name: str) -> dict | None:
    if folder is None:
        return None
    path = Path(folder) / name
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"{path}: cannot read: {exc}") from None


def _target(key, where, what, now, cmp, goal, unit):
    met = now >= goal if cmp == ">=" else now <= goal
    return {"key": key, "where": where, "what": what, "before": BEFORE.get(key), "now": round(float(now), 2),
            "target": f"{cmp} {goal:g} {unit}", "met": bool(met),
            "missed_by": None if met else round(abs(float(now) - goal), 2), "unit": unit}


def collect(cmu: dict | None, fresh: dict | None, real: dict | None) -> list[dict]:
    out = []
    if cmu is not None:
        where = f"CMU default ({cmu['dataset']['id']}), {cmu.get('split', 'test')} split, predicted orientation"
        parts = cmu["parts"]
        out.append(_target("cmu_parts_stored", where, "part accuracy, stored descriptors",
                           100 * parts["stored descriptors"]["accuracy"], ">=", 75, "%"))
        out.append(_target("cmu_parts_pipeline_pred", where, "part accuracy through the pipeline",
                           100 * parts["pipeline, pred orientation"]["accuracy"], ">=", 75, "%"))
        o = cmu["orientation"]["all"]
        for ax in "xyz":
            out.append(_target(f"cmu_orientation_{ax}", where, f"orientation error {ax.upper()} (RVM)",
                               o[f"error_deg_{ax}"], "<=", 8, "deg"))
        out.append(_target("cmu_joints_pred", where, "joints after the fit", cmu["overall"]["pred"]["after_mm"],
                           "<=", 55, "mm"))
    if fresh is not None:
        where = (f"fresh clone's default ({fresh['dataset']['id']}), built-in motions, "
                 f"{fresh.get('split', 'test')} split")
        seq = fresh["orientation"].get("with_sequence_flips", {}).get("all") or fresh["orientation"]["all"]
        mode = "pred+seq" if "pred+seq" in fresh["overall"] else "pred"
        out.append(_target("fresh_orientation_z", where, f"orientation error Z ({mode})", seq["error_deg_z"],
                           "<=", 15, "deg"))
        out.append(_target("fresh_joints_pred", where, f"joints after the fit ({mode})",
                           fresh["overall"][mode]["after_mm"], "<=", 70, "mm"))
    if real is not None:
        where = f"real capture ({real['masks']}, {real['n_cameras']} cameras)"
        out.append(_target("real_subset_agreement_mm", where, "disjoint 4-camera subsets: mean per-joint distance",
                           real["subsets"]["pairwise_mean_joint_distance_mm"], "<=", 40, "mm"))
        out.append(_target("real_inside_hull_pct", where, f"fitted joints inside the {real['n_cameras']}-view hull",
                           100 * real["all_views"]["joints_inside_hull"], ">=", 95, "%"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.targets", description=__doc__.split("\n")[0])
    ap.add_argument("--cmu", type=Path, help="evaluate report folder on the CMU default")
    ap.add_argument("--fresh", type=Path, help="evaluate report folder on a fresh clone's default")
    ap.add_argument("--real", type=Path, help="plausibility folder on the real capture")
    ap.add_argument("--out", type=Path, default=Path("bench/results/generalize.json"))
    a = ap.parse_args(argv)
    targets = collect(_read(a.cmu, "pose.json"), _read(a.fresh, "pose.json"), _read(a.real, "plausibility.json"))
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=False).stdout.strip() or None
    except OSError:
        commit = None
    doc = {"benchmark": "issue 9 targets", "when": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
           "commit": commit, "reports": {k: str(v) for k, v in (("cmu", a.cmu), ("fresh", a.fresh), ("real", a.real))
                                         if v is not None},
           "before_source": BEFORE_SOURCE, "met": sum(t["met"] for t in targets), "of": len(targets),
           "targets": targets}
    from models.store.files import write_bytes_atomic

    write_bytes_atomic(a.out, (json.dumps(doc, indent=1) + "\n").encode())
    for t in targets:
        state = "met" if t["met"] else f"missed by {t['missed_by']:g} {t['unit']}"
        print(f"{t['what']:<50} {t['before']!s:>7} -> {t['now']:>7g} {t['unit']:<3} ({t['target']}: {state})")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
