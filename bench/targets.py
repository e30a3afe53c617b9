"""The pipeline's accuracy goals, checked against the reports that measure them -> one JSON.

    python -m bench.targets --cmu reports/default --fresh FRESH_CLONE/reports/default \
        --real reports/lkB --humaneva HE_REPORT --out bench/results/generalize.json

``--cmu`` / ``--fresh`` / ``--humaneva``: ``hullforge evaluate`` report folders (their ``pose.json``) on the
CMU default, on a fresh clone's default (built-in motions) and on a dataset through the HumanEva-I rig;
``--real``: a ``hullforge plausibility`` folder (its
``plausibility.json``) on the real capture. Each goal (:data:`GOALS`) is read from its report and given
as the goal, the measured value, and met or missed by how much. Why a script and not a benchmark: the
evaluations take minutes each and are the docs' commands; this only gathers them, so the JSON and
docs/results.md cannot disagree.
"""

from __future__ import annotations

import argparse
import json
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path


@dataclass(frozen=True)
class Goal:
    """One goal: ``measure(report)`` compared with ``value`` by ``cmp`` (``">="`` or ``"<="``)."""

    key: str
    report: str                        # "cmu", "fresh", "real" or "humaneva"
    what: str
    cmp: str
    value: float
    unit: str
    measure: Callable[[dict], float]


def _fresh_mode(doc: dict) -> str:
    """The fresh clone is scored with the yaw's flips resolved along each sequence when the report has it."""
    return "pred+seq" if "pred+seq" in doc["overall"] else "pred"


def _fresh_yaw(doc: dict) -> float:
    o = doc["orientation"]
    return (o.get("with_sequence_flips", {}).get("all") or o["all"])["error_deg_z"]


def _joints(doc: dict, mode: str) -> float:
    """Refined joints where the report has them (datasets with stored masks), else the skeleton fit's."""
    row = doc["overall"][mode]
    return row["refined_mm"] if row.get("refined_mm") is not None else row["after_mm"]


#: The parts whose recall has its own goal (the small ones the forest reads worst).
SMALL_PARTS = ("L_Wrist", "R_Wrist", "L_Hand", "R_Hand")


def _small_parts(doc: dict) -> float:
    per_part = doc["parts"]["pipeline, pred orientation"]["per_part"]
    return 100 * min(per_part[p] for p in SMALL_PARTS)


def _stature_vs_hull_mm(doc: dict) -> float:
    return 1000 * abs(doc["all_views"]["body"]["stature_m"] - doc["hull"]["height_m"])


GOALS: tuple[Goal, ...] = (
    Goal("cmu_parts_stored", "cmu", "part accuracy, stored descriptors", ">=", 75, "%",
         lambda d: 100 * d["parts"]["stored descriptors"]["accuracy"]),
    Goal("cmu_parts_pipeline_pred", "cmu", "part accuracy through the pipeline", ">=", 82, "%",
         lambda d: 100 * d["parts"]["pipeline, pred orientation"]["accuracy"]),
    Goal("cmu_small_parts_recall", "cmu", "lowest wrist / hand recall through the pipeline", ">=", 40, "%",
         _small_parts),
    *(Goal(f"cmu_orientation_{ax}", "cmu", f"orientation error {ax.upper()} (RVM)", "<=", v, "deg",
           lambda d, ax=ax: d["orientation"]["all"][f"error_deg_{ax}"]) for ax, v in (("x", 5), ("y", 5), ("z", 8))),
    Goal("cmu_joints_pred", "cmu", "joints, refined, predicted orientation", "<=", 55, "mm",
         lambda d: _joints(d, "pred")),
    Goal("cmu_joints_gt", "cmu", "joints, refined, ground-truth orientation", "<=", 45, "mm",
         lambda d: _joints(d, "GT")),
    Goal("humaneva_joints_pred", "humaneva", "HumanEva-I rig: joints, refined, predicted orientation", "<=", 75, "mm",
         lambda d: _joints(d, "pred")),
    Goal("fresh_orientation_z", "fresh", "orientation error Z", "<=", 15, "deg", _fresh_yaw),
    Goal("fresh_joints_pred", "fresh", "joints after the fit", "<=", 70, "mm",
         lambda d: d["overall"][_fresh_mode(d)]["after_mm"]),
    Goal("real_subset_agreement_mm", "real", "disjoint 4-camera subsets: mean per-joint distance", "<=", 60, "mm",
         lambda d: d["subsets"]["pairwise_mean_joint_distance_mm"]),
    Goal("real_inside_every_mask_pct", "real", "fitted joints strictly inside every mask", ">=", 95, "%",
         lambda d: 100 * d["all_views"]["joints_inside_every_mask"]),
    Goal("real_stature_vs_hull_mm", "real", "estimated stature - hull height", "<=", 50, "mm",
         _stature_vs_hull_mm),
)


def _where(report: str, doc: dict) -> str:
    if report in ("cmu", "humaneva"):
        name = "CMU default" if report == "cmu" else "HumanEva-I rig"
        return f"{name} ({doc['dataset']['id']}), {doc.get('split', 'test')} split"
    if report == "fresh":
        return (f"fresh clone's default ({doc['dataset']['id']}), built-in motions, {doc.get('split', 'test')} "
                f"split, {_fresh_mode(doc)}")
    return f"real capture ({doc['masks']}, {doc['n_cameras']} cameras)"


def check(goal: Goal, measured: float, where: str = "") -> dict:
    """The goal against a measured value: met, and by how much it is missed (None when met)."""
    measured = round(float(measured), 2)
    met = measured >= goal.value if goal.cmp == ">=" else measured <= goal.value
    return {"key": goal.key, "where": where, "what": goal.what, "goal": f"{goal.cmp} {goal.value:g} {goal.unit}",
            "measured": measured, "unit": goal.unit, "met": bool(met),
            "missed_by": None if met else round(abs(measured - goal.value), 2)}


def collect(cmu: dict | None, fresh: dict | None, real: dict | None, humaneva: dict | None = None) -> list[dict]:
    """Every goal whose report is given, in :data:`GOALS` order."""
    docs = {"cmu": cmu, "fresh": fresh, "real": real, "humaneva": humaneva}
    return [check(g, g.measure(docs[g.report]), _where(g.report, docs[g.report]))
            for g in GOALS if docs[g.report] is not None]


def _read(folder: Path | None, name: str) -> dict | None:
    if folder is None:
        return None
    path = Path(folder) / name
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"{path}: cannot read: {exc}") from None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.targets", description=__doc__.split("\n")[0])
    ap.add_argument("--cmu", type=Path, help="evaluate report folder on the CMU default")
    ap.add_argument("--fresh", type=Path, help="evaluate report folder on a fresh clone's default")
    ap.add_argument("--real", type=Path, help="plausibility folder on the real capture")
    ap.add_argument("--humaneva", type=Path, help="evaluate report folder on a dataset through the HumanEva-I rig")
    ap.add_argument("--out", type=Path, default=Path("bench/results/generalize.json"))
    a = ap.parse_args(argv)
    goals = collect(_read(a.cmu, "pose.json"), _read(a.fresh, "pose.json"), _read(a.real, "plausibility.json"),
                    _read(a.humaneva, "pose.json"))
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=False).stdout.strip() or None
    except OSError:
        commit = None
    doc = {"benchmark": "goals", "when": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"), "commit": commit,
           "reports": {k: str(v) for k, v in (("cmu", a.cmu), ("fresh", a.fresh), ("real", a.real),
                                                ("humaneva", a.humaneva)) if v is not None},
           "met": sum(g["met"] for g in goals), "of": len(goals), "goals": goals}
    from models.store.files import write_bytes_atomic

    write_bytes_atomic(a.out, (json.dumps(doc, indent=1) + "\n").encode())
    for g in goals:
        state = "met" if g["met"] else f"missed by {g['missed_by']:g} {g['unit']}"
        print(f"{g['what']:<50} {g['measured']:>7g} {g['unit']:<3} (goal {g['goal']}: {state})")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
