"""benchmarks/levers.py: the sweeps' job graph, their reports against hand computations, inputs."""

from __future__ import annotations

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                "benchmarks"))
import levers  # noqa: E402
from test_reproduce import _fake_run  # noqa: E402


def _option(job, flag):
    return job.command[job.command.index(flag) + 1]


def test_the_sweeps_run_as_table_1_runs_from_one_stage_1_run_per_seed():
    args = levers.Args("alpha", iterations=20000, values=[0.0, 2.5], seeds=2, results="R",
                       data_dir="D")
    jobs = levers.build_jobs(args)
    assert [job.name for job in jobs] == ["td3_bc-alpha0-optimal-s0", "td3_bc-alpha2.5-optimal-s0",
                                          "td3_bc-alpha0-optimal-s1", "td3_bc-alpha2.5-optimal-s1"]
    assert _option(jobs[1], "--alpha") == "2.5" and _option(jobs[1], "--eval-every") == "5000"
    assert _option(jobs[1], "--dataset") == os.path.join("D", "optimal.npz")
    assert jobs[1].done_file == os.path.join("R", "runs", jobs[1].name, "results.json")
    args = levers.Args("tau", values=[0.0], seeds=2, results="R", stage1_runs="S",
                       stage1_name="stage1_init_n20000")
    jobs = levers.build_jobs(args)
    assert [job.name for job in jobs] == ["horible_vrn-tau0-mediocre-s0", "hbcq-tau0-mediocre-s0",
                                          "horible_vrn-tau0-mediocre-s1", "hbcq-tau0-mediocre-s1"]
    assert _option(jobs[3], "--stage1") == os.path.join("S", "stage1_init_n20000-mediocre-s1",
                                                        "checkpoint.pt")
    assert _option(jobs[3], "--threshold") == "0" and jobs[3].command[1] == "hbcq.py"


def test_alpha_report_splits_the_gap_to_bc(tmp_path):
    runs, bc_runs = tmp_path / "runs", tmp_path / "table" / "runs"
    for seed, (zero, default, bc) in enumerate([(0.4, 0.2, 0.8), (0.5, 0.1, 0.7)]):
        _fake_run(runs, "td3_bc-alpha0", "optimal", seed, [zero] * 3, [zero] * 3,
                  last_logged={"charts/q_mean": -10.0 - 2 * seed})
        _fake_run(runs, "td3_bc-alpha2.5", "optimal", seed, [default] * 3, [default] * 3,
                  last_logged={"charts/q_mean": -30.0})
        _fake_run(bc_runs, "bc", "optimal", seed, [bc] * 3, [bc] * 3)
    args = levers.Args("alpha", values=[0.0, 2.5], seeds=2, results=str(tmp_path),
                       bc_runs=str(bc_runs))
    report = levers.write_report(args)
    assert "| 0 | 2 | 0.450 +- 0.050 | 0.450 +- 0.050 | 0.450 +- 0.050 | 0.450 +- 0.050 | " \
           "-11.000 +- 1.000 |" in report
    # BC 0.75; alpha 0: 0.45, the ceiling 0.30; alpha 2.5: 0.15, the Q term 0.30
    assert "2 seeds of 10 iterations), best policies, setting 1: 0.750 +- 0.050" in report
    assert "ceiling) +0.300; alpha 0 minus each alpha (the Q term): 2.5: +0.300." in report
    assert (tmp_path / "levers.md").read_text() == report


def test_tau_report_pairs_each_run_with_the_stage_1_run_it_refines(tmp_path):
    runs, stage1_runs = tmp_path / "runs", tmp_path / "curves"
    constraint = {"allowed_1": 0.5, "allowed_2": 0.25, "allowed_3_or_more": 0.25}
    for seed, (start, last, best, overrules) in enumerate([(0.5, 0.55, 0.7, 0.1),
                                                           (0.6, 0.7, 0.7, 0.3)]):
        _fake_run(stage1_runs, "stage1_init", "mediocre", seed, [0.9] * 3, [start] * 3)
        _fake_run(runs, "horible_vrn-tau0.3", "mediocre", seed, [best] * 3, [last] * 3,
                  bcq_constraint={**constraint, "overrules_imitation": overrules})
    args = levers.Args("tau", values=[0.3], seeds=2, results=str(tmp_path),
                       stage1_runs=str(stage1_runs))
    report = levers.write_report(args)
    # last - start: +0.05, +0.10; best - start: +0.20, +0.10 (the start: the run's last policy)
    assert ("| horible_vrn | 0.3 | 2 | 0.075 +- 0.025 | 0.075 +- 0.025 | 0.150 +- 0.050 | "
            "0.150 +- 0.050 | 0.200 +- 0.100 | 0.500 / 0.250 / 0.250 |") in report
    assert "| hbcq | 0.3 | 0 | - | - | - | - | - | - / - / - |" in report


def test_a_missing_stage_1_run_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "mediocre.npz").write_bytes(b"")
    with pytest.raises(SystemExit):
        levers.main(levers.Args("tau", results=str(tmp_path / "out"), data_dir=str(tmp_path),
                                stage1_runs=str(tmp_path / "nowhere")))
    assert capsys.readouterr().err.strip().endswith(
        "stage1_init-mediocre-s0/checkpoint.pt: no such file; run stage 1 w init first "
        "(reproduce.py --rows stage1_init, or --refine-from N)")


def test_a_cell_of_one_seed_shows_no_standard_error():
    assert levers.cell([0.5]) == "0.500"
    assert levers.cell([0.4, 0.6]) == "0.500 +- 0.100"
    assert levers.cell([]) == "-"
