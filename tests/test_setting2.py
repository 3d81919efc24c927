"""benchmarks/setting2.py: a run made under the earlier setting 2 re-evaluated under the paper's,
with the run's own evaluation (setting 1 gives the recorded figure again), resumable."""

import json
import os
import sys

import pytest

import checkpoints
import evaluation
from conftest import ROOT, run_main

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import setting2  # noqa: E402


@pytest.fixture(scope="module")
def earlier_run(tiny_dataset, tmp_path_factory):
    """A finished bc run, first left alone as one made under the paper's setting 2, then with
    its results.json made to predate the settings revision."""
    results = tmp_path_factory.mktemp("results")
    folder = results / "runs" / "bc-optimal-s0"
    run_main("bc.py", "--dataset", tiny_dataset, "--iterations", "4", "--eval-every", "4",
             "--eval-episodes", "2", "--eval-layouts", "1", "--batch-size", "8", "--out", folder)
    setting2.main(setting2.Args(results=str(results), workers=1, out=str(results / "now")))
    assert not (results / "now" / "setting2.json").exists()  # nothing predates the revision
    assert "; 0 runs re-evaluated." in (results / "now" / "setting2.md").read_text()
    record = json.loads((folder / "results.json").read_text())
    assert record.pop("settings_revision") == 2
    (folder / "results.json").write_text(json.dumps(record))
    return results, record


def test_the_best_policy_is_re_evaluated_on_the_papers_setting_2(earlier_run, monkeypatch,
                                                                 capsys):
    results, recorded = earlier_run
    setting2.main(setting2.Args(results=str(results), workers=1, check_setting_1=True))
    record = json.loads((results / "setting2" / "setting2.json").read_text())
    entry = record["bc-optimal-s0"]
    best = recorded["sampled"]["best"]
    assert entry["before"] == {s: best[s] for s in ("setting_1", "setting_2")}
    assert entry["after"]["setting_1"] == entry["before"]["setting_1"]  # the run's own evaluation
    path = str(results / "runs" / "bc-optimal-s0" / "best_sampled.pt")
    episodes, reset_seed = evaluation.setting_episodes(2, 2, evaluation.eval_seed(0), layouts=1)
    assert {(lid, start, goal) for lid, start, goal in episodes} <= set(
        evaluation.POINTMAZENAV.pairs(2))
    assert entry["after"]["setting_2"] == evaluation.evaluate(
        checkpoints.load_policy(path), episodes, reset_seed, "sampled")["success_rate"]
    report = (results / "setting2" / "setting2.md").read_text()
    change = entry["after"]["setting_2"] - best["setting_2"]
    assert (f"| BC | {best['setting_2']:.3f} | {entry['after']['setting_2']:.3f} [0.614] | "
            f"{change:+.3f} | - | - | - |") in report  # one seed: no standard error
    assert "gives the recorded figure in 1" in report
    capsys.readouterr()

    def not_again(*args):
        raise AssertionError("a run already in setting2.json was evaluated again")
    monkeypatch.setattr(setting2, "evaluate_run", not_again)
    setting2.main(setting2.Args(results=str(results), workers=1))  # resumes: nothing to do
    assert json.loads((results / "setting2" / "setting2.json").read_text()) == record
