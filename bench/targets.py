"""The pipeline's accuracy goals, checked against the reports that measure them -> one JSON.

    python -m bench.targets --cmu reports/default --fresh FRESH_CLONE/reports/default \
        --real reports/lkB --out bench/results/generalize.json

``--cmu`` / ``--fresh``: ``hullforge evaluate`` report folders (their ``pose.json``) on the CMU default and
on a fresh clone's default (built-in motions); ``--real``: a ``hullforge plausibility`` folder (its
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
    report: str                        # "cmu", "fresh" or "real"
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


GOALS: tuple[Goal, ...] = (
    Goal("cmu_parts_stored", "cmu", "part accuracy, stored descriptors", ">=", 75, "%",
         lambda d: 100 * d["parts"]["stored descriptors"]["accuracy"]),
    Goal("cmu_parts_pipeline_pred", "cmu", "part accuracy through the pipeline", ">=", 75, "%",
         lambda d: 100 * d["parts"]["pipeline, pred orientation"]["accuracy"]),
    *(Goal(f"cmu_orientation_{ax}", "cmu", f"orientation error {ax.upper()} (RVM)", "<=", 8, "deg",
           lambda d, ax=ax: d["orientation"]["all"][f"error_deg_{ax}"]) for ax in "xyz"),
    Goal("cmu_joints_pred", "cmu", "joints after the fit", "<=", 55, "mm",
         lambda d: d["overall"]["pred"]["after_mm"]),
    Goal("fresh_orientation_z", "fresh", "orientation error Z", "<=", 15, "deg", _fresh_yaw),
    Goal("fresh_joints_pred", "fresh", "joints after the fit", "<=", 70, "mm",
         lambda d: d["overall"][_fresh_mode(d)]["after_mm"]),
    Goal("real_subset_agreement_mm", "real", "disjoint 4-camera subsets: mean per-joint distance", "<=", 40, "mm",
         lambda d: d["subsets"]["pairwise_mean_joint_distance_mm"]),
    Goal("real_inside_hull_pct", "real", "fitted joints inside the hull", ">=", 95, "%",
         lambda d: 100 * d["all_views"]["joints_inside_hull"]),
)


def _where(report: str, doc: dict) -> str:
    if report == "cmu":
        return f"CMU default ({doc['dataset']['id']}), {doc.get('split', 'test')} split, predicted orientation"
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


def collect(cmu: dict | None, fresh: dict | None, real: dict | None) -> list[dict]:
    """Every goal whose report is given, in :data:`GOALS` order."""
    docs = {"cmu": cmu, "fresh": fresh, "real": real}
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
    ap.add_argument("--out", type=Path, default=Path("bench/results/generalize.json"))
    a = ap.parse_args(argv)
    goals = collect(_read(a.cmu, "pose.json"), _read(a.fresh, "pose.json"), _read(a.real, "plausibility.json"))
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=False).stdout.strip() or None
    except OSError:
        commit = None
    doc = {"benchmark": "goals", "when": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"), "commit": commit,
           "reports": {k: str(v) for k, v in (("cmu", a.cmu), ("fresh", a.fresh), ("real", a.real)) if v is not None},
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
