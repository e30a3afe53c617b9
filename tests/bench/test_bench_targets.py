"""bench.targets: the issue's targets read from evaluate / plausibility reports, met or missed by how much."""

import json

from bench.targets import collect, main


def _pose(parts, pipeline, z, joints):
    return {"dataset": {"id": "d"}, "split": "test",
            "parts": {"stored descriptors": {"accuracy": parts}, "pipeline, pred orientation": {"accuracy": pipeline}},
            "orientation": {"all": {"error_deg_x": 7.0, "error_deg_y": 9.5, "error_deg_z": z},
                            "with_sequence_flips": {"all": {"error_deg_z": z / 2}}},
            "overall": {"pred": {"after_mm": joints}, "pred+seq": {"after_mm": joints - 10}}}


def test_targets_met_and_missed(tmp_path):
    real = {"masks": "m", "n_cameras": 20, "subsets": {"pairwise_mean_joint_distance_mm": 39.0},
            "all_views": {"joints_inside_hull": 0.9}}
    t = {x["key"]: x for x in collect(_pose(0.76, 0.70, 16.0, 89.0), _pose(0.8, 0.8, 20.0, 75.0), real)}
    assert t["cmu_parts_stored"]["met"] and t["cmu_parts_stored"]["now"] == 76.0
    assert not t["cmu_parts_pipeline_pred"]["met"] and t["cmu_parts_pipeline_pred"]["missed_by"] == 5.0
    assert t["cmu_orientation_x"]["met"] and t["cmu_orientation_y"]["missed_by"] == 1.5
    assert t["cmu_joints_pred"]["missed_by"] == 34.0
    assert t["fresh_orientation_z"]["now"] == 10.0 and t["fresh_orientation_z"]["met"]   # the pred+seq figures
    assert t["fresh_joints_pred"]["now"] == 65.0 and t["fresh_joints_pred"]["met"]
    assert t["real_subset_agreement_mm"]["met"] and t["real_inside_hull_pct"]["missed_by"] == 5.0
    for name, doc in (("cmu", _pose(0.76, 0.70, 16.0, 89.0)),):
        (tmp_path / name).mkdir()
        (tmp_path / name / "pose.json").write_text(json.dumps(doc))
    out = tmp_path / "g.json"
    assert main(["--cmu", str(tmp_path / "cmu"), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["of"] == 6 and doc["met"] == 2 and doc["targets"][0]["before"] == 69.4
