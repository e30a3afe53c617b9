"""bench.targets: each goal read from evaluate / plausibility reports, met or missed by how much."""

import json

import pytest

from bench.targets import GOALS, SMALL_PARTS, check, collect, main


def _pose(parts, pipeline, z, joints, seq=True, refined=None, small=0.3):
    orientation = {"all": {"error_deg_x": 4.0, "error_deg_y": 5.5, "error_deg_z": z}}
    overall = {"pred": {"after_mm": joints, "refined_mm": refined}, "GT": {"after_mm": joints - 5,
                                                                           "refined_mm": refined and refined - 8}}
    if seq:
        orientation["with_sequence_flips"] = {"all": {"error_deg_z": z / 2}}
        overall["pred+seq"] = {"after_mm": joints - 10}
    per_part = {p: 0.9 for p in ("LU_Head", "Neck")} | {p: small + 0.1 * i for i, p in enumerate(SMALL_PARTS)}
    return {"dataset": {"id": "d"}, "split": "test",
            "parts": {"stored descriptors": {"accuracy": parts},
                      "pipeline, pred orientation": {"accuracy": pipeline, "per_part": per_part}},
            "orientation": orientation, "overall": overall}


REAL = {"masks": "m", "n_cameras": 20, "subsets": {"pairwise_mean_joint_distance_mm": 59.0},
        "all_views": {"joints_inside_every_mask": 0.9, "body": {"stature_m": 1.58}}, "hull": {"height_m": 1.515}}


def test_goals_met_and_missed_by_how_much():
    t = {x["key"]: x for x in collect(_pose(0.76, 0.70, 16.0, 89.0, refined=60.0), _pose(0.8, 0.8, 20.0, 75.0),
                                      REAL, _pose(0.7, 0.7, 10.0, 80.0, refined=74.0))}
    assert list(t) == [g.key for g in GOALS]
    assert t["cmu_parts_stored"]["met"] and t["cmu_parts_stored"]["measured"] == 76.0
    assert t["cmu_parts_stored"]["missed_by"] is None
    assert not t["cmu_parts_pipeline_pred"]["met"] and t["cmu_parts_pipeline_pred"]["missed_by"] == 12.0
    assert t["cmu_small_parts_recall"]["measured"] == 30.0 and t["cmu_small_parts_recall"]["missed_by"] == 10.0
    assert t["cmu_orientation_x"]["met"] and t["cmu_orientation_y"]["missed_by"] == 0.5
    # the refined joints where the report has them
    assert t["cmu_joints_pred"]["measured"] == 60.0 and t["cmu_joints_pred"]["goal"] == "<= 55 mm"
    assert t["cmu_joints_gt"]["measured"] == 52.0 and t["cmu_joints_gt"]["missed_by"] == 7.0
    assert t["humaneva_joints_pred"]["met"] and "HumanEva" in t["humaneva_joints_pred"]["where"]
    # the fresh clone is scored with the yaw's flips resolved along each sequence when the report has it
    assert t["fresh_orientation_z"]["measured"] == 10.0 and t["fresh_orientation_z"]["met"]
    assert t["fresh_joints_pred"]["measured"] == 65.0 and t["fresh_joints_pred"]["met"]
    assert "pred+seq" in t["fresh_joints_pred"]["where"]
    assert t["real_subset_agreement_mm"]["met"] and t["real_inside_every_mask_pct"]["missed_by"] == 5.0
    assert t["real_stature_vs_hull_mm"]["measured"] == 65.0 and t["real_stature_vs_hull_mm"]["missed_by"] == 15.0
    assert not any("before" in x or "now" in x for x in t.values())    # goals only, no stored past figures


def test_without_refined_rows_the_skeleton_fit_is_scored():
    t = {x["key"]: x for x in collect(_pose(0.76, 0.70, 16.0, 54.0), None, None)}
    assert t["cmu_joints_pred"]["measured"] == 54.0 and t["cmu_joints_pred"]["met"]
    assert t["cmu_joints_gt"]["measured"] == 49.0


def test_fresh_clone_without_sequence_rows_uses_per_frame_figures():
    t = {x["key"]: x for x in collect(None, _pose(0.8, 0.8, 20.0, 75.0, seq=False), None)}
    assert set(t) == {"fresh_orientation_z", "fresh_joints_pred"}
    assert t["fresh_orientation_z"]["missed_by"] == 5.0 and t["fresh_joints_pred"]["missed_by"] == 5.0
    assert t["fresh_joints_pred"]["where"].endswith(", pred")


@pytest.mark.parametrize("key, measured, met, missed_by", [
    ("cmu_joints_pred", 55.0, True, None),           # a "<=" goal is met at the goal itself
    ("cmu_joints_pred", 55.004, True, None),         # measured values are compared at 2 decimals
    ("cmu_joints_pred", 55.02, False, 0.02),
    ("real_inside_every_mask_pct", 95.0, True, None),      # a ">=" goal likewise
    ("real_inside_every_mask_pct", 94.5, False, 0.5),
])
def test_check_at_the_goal_boundary(key, measured, met, missed_by):
    r = check(next(g for g in GOALS if g.key == key), measured)
    assert (r["met"], r["missed_by"]) == (met, missed_by)


def test_main_writes_the_goals_of_the_given_reports(tmp_path, capsys):
    (tmp_path / "cmu").mkdir()
    (tmp_path / "cmu" / "pose.json").write_text(json.dumps(_pose(0.76, 0.70, 16.0, 89.0, refined=60.0)))
    out = tmp_path / "g.json"
    assert main(["--cmu", str(tmp_path / "cmu"), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["of"] == 8 and doc["met"] == 2        # parts stored and orientation X met; the rest missed
    assert [g["met"] for g in doc["goals"]] == [True, False, False, True, False, False, False, False]
    assert "missed by 5 mm" in capsys.readouterr().out
