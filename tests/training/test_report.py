"""The training report's RVM line: relevance vectors against the rows fitted, and whether the solver converged."""

from __future__ import annotations

from training.report import write_report


def _results(solver: dict) -> dict:
    metrics = {"train_frames": 1000, "train_rows": 3000, "n_relevance_vectors": 597, "solver": solver,
               "test": {"error_deg_x": 7.4, "error_deg_y": 3.7, "error_deg_z": 13.8, "n_frames": 240}}
    return {"dataset": {"id": "d-1", "name": "d", "manifest_sha256": "0" * 64, "frames": {"train": 1000}},
            "models": {"rvm": {"artifact": "a/orientation_rvm/v0001", "fit_seconds": 1.0, "metrics": metrics}},
            "eval": {}, "held": {}}


def test_rvm_line_names_rows_fraction_and_convergence(tmp_path):
    md = write_report(_results({"steps": 2011, "max_iter": 5000, "converged": True}), tmp_path / "a").read_text()
    assert "RVM relevance vectors kept: 597 of 3000 training rows (19.9 %; 1000 frames), converged in 2011 steps." in md
    md = write_report(_results({"steps": 1000, "max_iter": 1000, "converged": False}), tmp_path / "b").read_text()
    assert "597 of 3000 training rows (19.9 %; 1000 frames), stopped at max_iter (1000 steps) without converging." in md


def test_rvm_line_of_a_card_without_rows_counts_frames(tmp_path):
    res = _results({})
    del res["models"]["rvm"]["metrics"]["train_rows"]
    md = write_report(res, tmp_path).read_text()
    assert "RVM relevance vectors kept: 597 of 1000 training frames." in md
