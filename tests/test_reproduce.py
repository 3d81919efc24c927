"""reproduce.py: the job graph, resume, a failing job, table aggregation, the Dask backend."""

import json
import os
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch

import checkpoints
import cli
import common
import harness
import networks
import reproduce


def _job(tmp_path, name, code=0, needs=(), log=None):
    """A job that appends its name to `log`, then writes its done file (or exits with `code`)."""
    done = tmp_path / name / "results.json"
    script = (f"import os, sys; open({str(log)!r}, 'a').write({name!r} + '\\n'); "
              f"os.makedirs({str(done.parent)!r}, exist_ok=True); "
              f"sys.exit({code}) if {code} else open({str(done)!r}, 'w').write('{{}}')")
    return reproduce.Job(name, [sys.executable, "-c", script], str(done), list(needs))


def _local(jobs, workers=2):
    with ThreadPoolExecutor(workers) as pool:
        return reproduce.execute(jobs, lambda job: pool.submit(reproduce.run_job, job), 0.05)


def test_job_graph_dependencies():
    args = reproduce.Args(preset="quick", seeds=2, results="R", data_dir="D")
    jobs = {job.name: job for job in reproduce.build_jobs(args)}
    per_dataset_seed = 1 + len(reproduce.ROWS)  # the HHIM init and every row
    assert len(jobs) == 2 * (1 + 2 * per_dataset_seed)
    assert jobs["stage1_init-mediocre-s1"].needs == ["data-mediocre", "hhim_init-mediocre-s1"]
    assert jobs["horible_vrn-optimal-s0"].needs == ["data-optimal", "stage1_init-optimal-s0"]
    assert jobs["hbcq-optimal-s1"].needs == ["data-optimal", "stage1_init-optimal-s1"]
    assert jobs["bc_vrn-optimal-s0"].needs == ["data-optimal"]
    command = jobs["stage1_init-optimal-s0"].command
    assert command[command.index("--init") + 1] == os.path.join(
        "R", "runs", "hhim_init-optimal-s0", "checkpoint.pt")
    assert command[command.index("--iterations") + 1] == "750"
    assert command[command.index("--eval-every") + 1] == "750"  # one evaluation, at the end
    assert jobs["hhim_init-optimal-s0"].command[jobs["hhim_init-optimal-s0"].command.index(
        "--iterations") + 1] == "250"
    assert jobs["data-optimal"].done_file == os.path.join("D", "optimal.npz")


def test_slots_dispatch_in_list_order_so_a_chain_finishes_first(tmp_path):
    """One slot: d (needs a) runs before c, which comes after it in the list; with every ready
    job queued at once (no slots), c would be queued before d was ready."""
    log = tmp_path / "order.txt"
    jobs = [_job(tmp_path, "a", log=log), _job(tmp_path, "b", log=log),
            _job(tmp_path, "d", needs=["a"], log=log), _job(tmp_path, "c", log=log)]
    with ThreadPoolExecutor(1) as pool:
        status = reproduce.execute(jobs, lambda job: pool.submit(reproduce.run_job, job), 0.05,
                                   slots=1)
    assert set(status.values()) == {"done"}
    assert log.read_text().split() == ["a", "b", "d", "c"]


def test_jobs_go_seed_by_seed():
    names = [job.name for job in reproduce.build_jobs(
        reproduce.Args(preset="quick", seeds=2, results="R", data_dir="D"))]
    assert names[:2] == ["data-optimal", "data-mediocre"]
    assert names.index("hbcq-mediocre-s0") < names.index("hhim_init-optimal-s1")


def test_order_resume_and_a_failing_job(tmp_path):
    log = tmp_path / "order.txt"
    jobs = [_job(tmp_path, "a", log=log), _job(tmp_path, "b", needs=["a"], log=log),
            _job(tmp_path, "bad", code=3, needs=["a"], log=log),
            _job(tmp_path, "after_bad", needs=["bad"], log=log),
            _job(tmp_path, "c", needs=["b"], log=log)]
    status = _local(jobs)
    assert status == {"a": "done", "b": "done", "bad": "failed", "after_bad": "skipped", "c": "done"}
    order = log.read_text().split()
    assert order[0] == "a" and order.index("b") < order.index("c") and "after_bad" not in order
    log.write_text("")
    status = _local(jobs)  # resume: finished jobs are not run again, the failed one is retried
    assert log.read_text().split() == ["bad"]
    assert status["a"] == "done" and status["after_bad"] == "skipped"


def test_mean_and_standard_error_against_a_hand_computation():
    mean, se = reproduce.mean_se([0.5, 0.7, 0.9])
    assert mean == pytest.approx(0.7)
    assert se == pytest.approx(np.sqrt(((0.2**2 + 0 + 0.2**2) / 2) / 3))
    assert reproduce.mean_se([0.4]) == (0.4, 0.0)


def _fake_run(runs, name, dataset, seed, best, last, iteration=10, **extra):
    """A finished run's results.json: `best` and `last` under the sampled protocol, half of
    them under the mean protocol, one evaluation at `iteration`; `extra`: more of its fields."""
    folder = runs / f"{name}-{dataset}-s{seed}"
    folder.mkdir(parents=True)
    settings = ("setting_1", "setting_2", "setting_3")
    halved = {"sampled": 1.0, "mean": 0.5}
    protocols = {p: {"best": {s: v * f for s, v in zip(settings, best)},
                     "last": {s: v * f for s, v in zip(settings, last)}} for p, f in halved.items()}
    curve = [{"iteration": iteration, **{p: protocols[p]["last"] for p in halved}}]
    json.dump({**protocols, "curve": curve, "wall_time_s": 60.0, **extra},
              open(folder / "results.json", "w"))


def test_a_cell_of_one_seed_shows_the_mean_alone(tmp_path):
    assert reproduce.cell(0.5, 0.0, 1) == "0.500"
    assert reproduce.cell(0.05, 0.0, 1, signed=True) == "+0.050"
    assert reproduce.cell(0.5, 0.0123, 3) == "0.500 +- 0.012"
    assert reproduce.cell(-0.25, 0.05, 2, signed=True) == "-0.250 +- 0.050"
    runs = tmp_path / "runs"
    _fake_run(runs, "bc", "optimal", 0, [0.5, 0.4, 0.3], [0.2, 0.1, 0.0])
    text = "".join(reproduce.protocol_section(reproduce.aggregate(str(runs)), None, "sampled"))
    assert "| BC | 0.500 | 0.400 | 0.300 | - | - | - |" in text
    assert "| BC | 0.200 | 0.100 | 0.000 | - | - | - |" in text  # the last policies


def test_table_and_verdicts_are_computed_from_the_runs(tmp_path):
    runs = tmp_path / "runs"
    for seed, (a, b) in enumerate([(0.9, 0.2), (0.8, 0.3)]):
        _fake_run(runs, "bc_vrn", "optimal", seed, [a, a, a], [a - 0.1] * 3)
        _fake_run(runs, "bc", "optimal", seed, [b, b, b], [b] * 3)
    _fake_run(runs, "bc_vrn_extra", "optimal", 0, [0.0] * 3, [0.0] * 3)  # another row's prefix
    table = reproduce.aggregate(str(runs))
    assert table["BC VRN", "optimal"]["seeds"] == 2
    assert table["BC VRN", "optimal"]["best"]["setting_3"] == pytest.approx((0.85, 0.05))
    assert table["BC VRN", "optimal"]["last"]["setting_1"] == pytest.approx((0.75, 0.05))
    assert table["BC VRN", "optimal"]["curves"] == [[{"iteration": 10, **{s: pytest.approx(v)
                                                      for s in reproduce.SETTINGS}}]
                                                    for v in (0.8, 0.7)]
    mean = reproduce.aggregate(str(runs), "mean")
    assert mean["BC VRN", "optimal"]["best"]["setting_3"] == pytest.approx((0.425, 0.025))
    line = reproduce.compare(table, "BC VRN", "BC", "optimal", "setting_3")
    assert "+0.600 +- 0.071: holds" in line
    both = reproduce.compare(table, "BC VRN", "BC", "optimal", "setting_3", ("best", "last"))
    assert both == ("BC VRN - BC (optimal, 3): best +0.600 +- 0.071: holds; "
                    "last +0.500 +- 0.071: holds")  # last: 0.75 - 0.25
    assert "missing runs" in reproduce.compare(table, "HHIM", "BC", "optimal", "setting_3")
    _fake_run(runs, "hhim", "optimal", 0, [0.5] * 3, [0.5] * 3)
    table = reproduce.aggregate(str(runs))
    assert "+0.350, one seed only: no standard error, no verdict" in reproduce.compare(
        table, "BC VRN", "HHIM", "optimal", "setting_3")
    for seed in (1, 2):  # HHIM at 0.5 on every seed, BC at 0.2/0.3: spread in BC only
        _fake_run(runs, "hhim", "optimal", seed, [0.5] * 3, [0.5] * 3)
    _fake_run(runs, "bc", "optimal", 2, [0.25] * 3, [0.25] * 3)
    for seed in range(3):  # stage 1 w init at 0.6 on every seed: no spread in either row
        _fake_run(runs, "stage1_init", "optimal", seed, [0.6] * 3, [0.6] * 3)
    table = reproduce.aggregate(str(runs))
    assert "+0.250 +- 0.029: holds" in reproduce.compare(table, "HHIM", "BC", "optimal", "setting_3")
    assert "+0.100 +- 0.000, no spread over seeds: no verdict" in reproduce.compare(
        table, "Stage 1, w init", "HHIM", "optimal", "setting_3")
    _fake_run(runs, "hhim_init", "optimal", 0, [0.1] * 3, [0.1] * 3, iteration=4)
    _fake_run(runs, "hhim", "mediocre", 0, [0.5] * 3, [0.5] * 3, iteration=20)
    report = reproduce.write_report(reproduce.Args(results=str(tmp_path), table_only=True), 1.0)
    assert ("Iterations per row (its runs' last evaluation): BC 10, BC VRN 10, HHIM 10/20, "
            "Stage 1, w init 10, HHIM init 4.") in report.split("\n")[2]
    sampled, mean = report.split('## Protocol "mean"')
    assert '## Protocol "sampled" (the headline)' in sampled
    assert "| BC VRN | 0.850 +- 0.050 [0.984 +- 0.003]" in sampled
    assert "| BC VRN | 0.425 +- 0.025 [0.984 +- 0.003]" in mean
    assert sampled.count("row orderings as in the paper") == mean.count("row orderings") == 1
    for name in ("table1.md", "table1.png", "curves.png", "table1_mean.png", "curves_mean.png"):
        assert (tmp_path / name).exists(), name


def test_option_recovery_is_averaged_over_the_runs_that_measured_it(tmp_path):
    runs = tmp_path / "runs"
    for seed, (labelled, relabelled, permutation) in enumerate(
            [(0.9, 0.9, [0, 1, 2, 3]), (0.3, 0.5, [2, 1, 0, 3])]):
        _fake_run(runs, "stage1_init", "optimal", seed, [0.5] * 3, [0.5] * 3,
                  option_accuracy=labelled, option_accuracy_best_permutation=relabelled,
                  best_permutation=permutation)
    _fake_run(runs, "stage1", "mediocre", 0, [0.5] * 3, [0.5] * 3)  # a dataset without options
    _fake_run(runs, "bc", "optimal", 0, [0.5] * 3, [0.5] * 3)
    section = "".join(reproduce.option_recovery_section(reproduce.aggregate(str(runs))))
    assert "| Stage 1, w init | optimal | 0.600 +- 0.300 | 0.700 +- 0.200 | 1/2 |" in section
    assert "| Stage 1 |" not in section and "| BC |" not in section
    report = reproduce.write_report(reproduce.Args(results=str(tmp_path), table_only=True), 1.0)
    assert section in report
    assert reproduce.option_recovery_section(reproduce.aggregate(str(tmp_path / "none"))) == []


def test_stage_2_is_paired_with_the_stage_1_run_it_refines(tmp_path):
    runs = tmp_path / "runs"
    # per seed: stage 1 w init best, last; HORIBLe-VRN best, last (setting 1; 2 and 3 alike)
    for seed, (s1_best, s1_last, best, last) in enumerate([(0.8, 0.6, 0.8, 0.7),
                                                            (0.9, 0.7, 0.9, 0.9)]):
        _fake_run(runs, "stage1_init", "mediocre", seed, [s1_best] * 3, [s1_last] * 3)
        _fake_run(runs, "horible_vrn", "mediocre", seed, [best] * 3, [last] * 3)
    _fake_run(runs, "horible_vrn", "mediocre", 2, [1.0] * 3, [1.0] * 3)  # no stage 1 run
    _fake_run(runs, "horible_vrn", "optimal", 0, [1.0] * 3, [1.0] * 3)  # one seed: no section
    _fake_run(runs, "stage1_init", "optimal", 0, [1.0] * 3, [1.0] * 3)
    section = "".join(reproduce.refinement_section(reproduce.aggregate(str(runs))))
    assert ("| mediocre | HORIBLe-VRN last - stage 1 w init last (its start) | 2 | "
            "+0.150 +- 0.050: holds |") in section
    assert ("| mediocre | HORIBLe-VRN best - stage 1 w init last | 2 | +0.200 +- 0.000, "
            "no spread over seeds: no verdict |") in section
    assert ("| mediocre | HORIBLe-VRN best - stage 1 w init best | 2 | +0.000 +- 0.000: "
            "not significant |") in section
    assert "| optimal |" not in section
    mean = "".join(reproduce.refinement_section(reproduce.aggregate(str(runs), "mean"), "mean"))
    assert "(mean, paired by seed)" in mean and "| 2 | +0.075 +- 0.025: holds |" in mean
    report = reproduce.write_report(reproduce.Args(results=str(tmp_path), table_only=True), 1.0)
    assert section in report and mean in report
    assert reproduce.refinement_section(reproduce.aggregate(str(tmp_path / "none"))) == []


def test_dask_local_cluster_runs_the_same_jobs(tmp_path):
    distributed = pytest.importorskip("distributed")
    log = tmp_path / "order.txt"
    jobs = [_job(tmp_path, "a", log=log), _job(tmp_path, "b", needs=["a"], log=log),
            _job(tmp_path, "bad", code=1, log=log)]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        status = reproduce.execute(
            jobs, lambda job: client.submit(reproduce.run_job, job, pure=False), 0.05)
    assert status == {"a": "done", "b": "done", "bad": "failed"}
    assert log.read_text().split().index("a") < log.read_text().split().index("b")


def test_tiny_end_to_end_run(tmp_path, capsys):
    """Every hierarchical row with 4 iterations on a small dataset of 12 episodes: the jobs are
    the scripts' real command lines, run as reproduce.py runs them (the flat scripts run end to
    end in test_flat.py). The mediocre dataset's jobs and the optimal dataset's flat rows are
    finished runs already, so that the run resumes past them and the table holds every cell."""
    from conftest import run_main, run_script
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    run_main("collect_data.py", "--collector", "scripted", "--rollouts-per-pair", "1",
             "--pairs-per-layout", "1", "--out", data_dir / "optimal.npz", "--eval-episodes", "0")
    (data_dir / "mediocre.npz").write_bytes((data_dir / "optimal.npz").read_bytes())
    results = tmp_path / "results"
    for name in ["hhim_init"] + [name for name, _, _, _ in reproduce.ROWS.values()]:
        _fake_run(results / "runs", name, "mediocre", 0, [0.25] * 3, [0.25] * 3, iteration=4)
    for name, _, kind, _ in reproduce.ROWS.values():
        if kind == "flat":
            _fake_run(results / "runs", name, "optimal", 0, [0.5] * 3, [0.5] * 3, iteration=4)
    command = ["reproduce.py", "--preset", "smoke", "--results", str(results), "--data-dir",
               str(data_dir), "--workers", "2", "--extra=--batch-size 8 --eval-layouts 1"]
    result = run_script(*command, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "22 jobs, 16 already done, 6 to run" in result.stdout
    assert "FAILED" not in result.stdout and "did not finish" not in result.stdout
    table, recovery = (results / "table1.md").read_text().split("## Stage 1's option recovery")
    for row in reproduce.ROWS:
        assert f"| {row} | " in table and f"| {row} | - " not in table
        # best and last policies, and the deviations from the paper (IQL: none), of both
        # protocols
        assert table.count(f"| {row} | ") == (4 if row == "IQL" else 6)
    assert "Beyond the paper (no paper value, not in the fidelity figures): IQL." in table
    for row in reproduce.ROWS:  # the mediocre columns: the finished runs' 0.25
        best = next(line for line in table.splitlines() if line.startswith(f"| {row} | "))
        assert best.split(" | ")[4].startswith("0.250"), best
    # the stage-1 runs on optimal data measured it; the finished mediocre runs did not
    rows = [line.split(" | ")[:2] for line in recovery.splitlines() if line.startswith("| Stage")]
    assert rows == [["| Stage 1", "optimal"], ["| Stage 1, w init", "optimal"]]
    assert (results / "table1.png").exists() and (results / "curves.png").exists()
    capsys.readouterr()
    reproduce.main(cli.parse(reproduce.Args, command[1:]))  # resumes: nothing left to run
    assert "22 jobs, 22 already done, 0 to run" in capsys.readouterr().out
    cut = results / "runs" / "bc-mediocre-s0" / "results.json"  # a bad copy, a full disk
    half = cut.read_text()[:100]
    cut.write_text(half)
    reproduce.main(cli.parse(reproduce.Args, command[1:]))  # that job alone runs again
    out = capsys.readouterr().out
    assert f"damaged: {cut} does not parse (JSONDecodeError" in out
    assert "22 jobs, 21 already done, 1 to run" in out and "finished bc-mediocre-s0" in out
    assert reproduce.load_results(str(cut))[1] is None
    assert (cut.parent / "results.json.damaged").read_text() == half


def test_best_policy_is_one_evaluation_chosen_on_setting_1_ties_to_the_later():
    sampled = [(0.5, 0.9, 0.9), (0.7, 0.1, 0.2), (0.7, 0.3, 0.4), (0.6, 1.0, 1.0)]
    mean = [(0.1, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.5, 0.5), (0.1, 0.2, 0.2)]
    curve = [{"iteration": i + 1, **{p: dict(zip(reproduce.SETTINGS, values[i]))
                                     for p, values in (("sampled", sampled), ("mean", mean))}}
             for i in range(4)]
    # not the per-column maxima (0.7, 1.0, 1.0); each protocol has its own best
    assert harness.best_evaluation(curve, "sampled") == curve[2]
    assert harness.best_evaluation(curve, "mean") == curve[3]


def test_fidelity_figures_against_a_hand_made_table():
    """Two rows, one column differing: hand-counted cells, deviation and orderings."""
    rows = [row for row in reproduce.ROWS if row != "IQL"]  # IQL: beyond the paper
    paper = {row: [(0.5, 0.0)] * 6 for row in rows}
    paper["BC"] = [(0.9, 0.0), (0.5, 0.0), (0.52, 0.0), (0.2, 0.0), (0.2, 0.0), (0.2, 0.0)]
    ours = {("BC", "optimal"): [0.85, 0.7, 0.1], ("BC VRN", "optimal"): [0.6, 0.5, 0.5],
            ("BC", "mediocre"): [0.2, 0.2, 0.5], ("BC VRN", "mediocre"): [0.5, 0.5, 0.5],
            ("IQL", "optimal"): [0.0, 0.0, 0.0]}  # no paper value: counts nowhere
    table = {key: {"best": {s: (v, 0.0) for s, v in zip(reproduce.SETTINGS, values)}}
             for key, values in ours.items()}
    figures = reproduce.fidelity(table, paper)
    # |deviations|: BC .05 .2 .42 0 0 .3; BC VRN .1 0 0 0 0 0 -> 9 of 12 within 0.10
    assert figures["cells"] == 12 and figures["within_0.10"] == 9
    assert figures["mean_absolute_deviation"] == pytest.approx(1.07 / 12)
    # pairs with paper gap > 0.05: optimal 1 (BC > VRN: ours too), mediocre 1-3 (BC < VRN:
    # ours 0.2 < 0.5 twice, 0.5 = 0.5 a tie); optimal 2 and 3 gaps are 0 and 0.02
    assert figures["pairs"] == 4 and figures["orderings"] == pytest.approx(3 / 4)
    assert figures["signed"]["BC"] == pytest.approx([-0.05, 0.2, -0.42, 0.0, 0.0, 0.3])
    assert figures["signed"]["HHIM"] == [None] * 6 and "IQL" not in figures["signed"]
    assert figures["far_rows"] == []  # BC is more than 0.15 off in 3 of its 6 columns: not most
    table["BC", "mediocre"]["best"]["setting_1"] = (0.0, 0.0)  # now 4 of 6
    assert reproduce.fidelity(table, paper)["far_rows"] == ["BC"]
    for key, entry in table.items():  # last policies at the paper's values: all within, none far
        entry["last"] = {s: (paper[key[0]][3 * reproduce.DATASETS.index(key[1]) + i][0], 0.0)
                         for i, s in enumerate(reproduce.SETTINGS)} if key[0] in paper else {}
    last = reproduce.fidelity(table, paper, "last")
    assert (last["cells"], last["within_0.10"], last["far_rows"]) == (12, 12, [])
    assert last["mean_absolute_deviation"] == 0.0 and last["orderings"] == 1.0


def test_a_failed_job_still_writes_the_table_then_exits_1(tmp_path, monkeypatch, capsys):
    runs = tmp_path / "runs"
    _fake_run(runs, "bc", "optimal", 0, [0.5] * 3, [0.5] * 3)  # a finished job: not run again
    finished = reproduce.Job("bc-optimal-s0", [sys.executable, "-c", "raise SystemExit(3)"],
                             str(runs / "bc-optimal-s0" / "results.json"), [])
    jobs = [finished, _job(tmp_path, "bad", code=1, log=tmp_path / "log.txt")]
    monkeypatch.setattr(reproduce, "build_jobs", lambda args: jobs)
    with pytest.raises(SystemExit) as exit_info:
        reproduce.main(reproduce.Args(preset="smoke", results=str(tmp_path),
                                      data_dir=str(tmp_path), workers=1))
    assert "1 of 2 jobs did not finish" in str(exit_info.value)
    assert "1 jobs did not finish: bad" in capsys.readouterr().out
    assert "1 seed per row" in (tmp_path / "table1.md").read_text()


def test_finished_files_made_in_another_world_are_refused(tmp_path, capsys):
    """A dataset or run made under other physics must not be reused: one line, exit status 2."""
    data_dir, results = tmp_path / "data", tmp_path / "results"
    data_dir.mkdir()
    np.savez(data_dir / "optimal.npz",
             meta=json.dumps({"physics": {**common.physics(), "REVERSE_THRUST": 0.15}}))
    np.savez(data_dir / "mediocre.npz", meta=json.dumps({"physics": common.physics()}))  # fine
    _fake_run(results / "runs", "bc", "optimal", 0, [0.5] * 3, [0.5] * 3)
    run = results / "runs" / "bc-optimal-s0"
    torch.save({"format": checkpoints.CHECKPOINT_FORMAT, "algorithm": "bc"},
               run / "checkpoint.pt")  # no physics record: world v2
    with pytest.raises(SystemExit) as exit_info:
        reproduce.main(reproduce.Args(preset="smoke", results=str(results),
                                      data_dir=str(data_dir), workers=1))
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "(2 finished files so)" in error
    assert "optimal.npz: it was made under other physics: REVERSE_THRUST 0.15 (now 0.08)" in error
    assert reproduce.not_reusable(reproduce.Job("bc-optimal-s0", [], str(run / "results.json"))) \
        == f"{run / 'checkpoint.pt'}: it was made under other physics: REVERSE_THRUST 0.15 (now 0.08)"


def test_finished_runs_of_the_other_mlp_input_are_refused(tmp_path, capsys):
    run = tmp_path / "runs" / "bc-optimal-s0"
    run.mkdir(parents=True)
    (run / "results.json").write_text("{}")
    checkpoints.save_checkpoint(str(run / "checkpoint.pt"), "bc", harness.TrainArgs(),
                                checkpoints.flat_entry(networks.GaussianMLP()))
    job = reproduce.Job("bc-optimal-s0", [], str(run / "results.json"))
    assert reproduce.not_reusable(job, "relative") is None
    assert reproduce.not_reusable(job, "paper") == \
        f"{run / 'checkpoint.pt'}: trained with --mlp-input relative, this table has paper"


def test_in_another_world_the_jobs_collect_and_train_there():
    args = reproduce.Args(preset="quick", seeds=2, results="R", data_dir="D",
                          world="pointmaze-large")
    jobs = {job.name: job for job in reproduce.build_jobs(args)}
    rows = {name for row, (name, *_rest) in reproduce.ROWS.items() if row in reproduce.WORLD_ROWS}
    assert {name.rsplit("-", 2)[0] for name in jobs} == rows | {"hhim_init", "data"}
    assert len(jobs) == 2 * (1 + 2 * (1 + len(reproduce.WORLD_ROWS)))
    assert jobs["data-optimal"].done_file == os.path.join("D", "pointmaze-large-optimal.npz")
    collect = jobs["data-mediocre"].command
    assert collect[collect.index("--world") + 1] == "pointmaze-large"
    for job in jobs.values():
        assert job.command[job.command.index("--world") + 1] == "pointmaze-large", job.name
    stage1 = jobs["stage1_init-optimal-s1"].command
    assert stage1[stage1.index("--init") + 1] == os.path.join(
        "R", "runs", "hhim_init-optimal-s1", "checkpoint.pt")
    assert stage1[stage1.index("--dataset") + 1] == os.path.join("D", "pointmaze-large-optimal.npz")


def test_a_dataset_of_another_world_is_not_reused(tmp_path):
    path = tmp_path / "optimal.npz"
    np.savez(path, meta=json.dumps({"world": "pointmaze-large", "physics": {}}))
    assert reproduce.not_reusable(reproduce.Job("data-optimal", [], str(path))) == \
        f"{path}: a dataset of the world pointmaze-large, this table is in pointmazenav"


def test_another_worlds_table_has_its_rows_and_no_paper_values(tmp_path):
    runs = tmp_path / "runs"
    for seed, value in enumerate([0.5, 0.7]):
        _fake_run(runs, "bc", "optimal", seed, [value] * 3, [value] * 3)
    report = reproduce.write_report(reproduce.Args(results=str(tmp_path), table_only=True,
                                                   world="pointmaze-large"), 1.0)
    assert report.startswith("# Table 1's rows in pointmaze-large")
    assert ("`python reproduce.py --world pointmaze-large` (the tables rebuilt from its finished "
            "runs by --table-only)") in report
    assert "| BC | " + "0.600 +- 0.100 | " * 3 + "- | - | - |" in report
    assert "| HBCQ |" not in report and "| Stage 1 |" not in report
    assert "Fidelity" not in report and "HBCQ" not in report
    assert "H.3 (stage 2 improves on stage 1 w init on mediocre data):" in report


def test_a_run_whose_results_json_is_damaged_is_named_and_left_out_of_the_table(tmp_path, capsys):
    runs = tmp_path / "runs"
    for seed in (0, 1, 2):
        _fake_run(runs, "bc", "optimal", seed, [0.5] * 3, [0.5] * 3)
    whole = json.loads((runs / "bc-optimal-s0" / "results.json").read_text())
    assert reproduce.load_results(str(runs / "bc-optimal-s0" / "results.json")) == (whole, None)
    cut, keyless = (runs / f"bc-optimal-s{seed}" / "results.json" for seed in (1, 2))
    cut.write_text(cut.read_text()[:40])
    keyless.write_text(json.dumps({**whole, "curve": [{"iteration": 10, "sampled": {}}]}))
    assert reproduce.load_results(str(cut))[1].startswith("does not parse (JSONDecodeError")
    assert reproduce.load_results(str(keyless))[1].startswith("lacks a figure (KeyError")
    assert reproduce.load_results(str(tmp_path / "none.json"))[1].startswith("does not parse")
    (tmp_path / "list.json").write_text("[]")
    assert reproduce.load_results(str(tmp_path / "list.json")) == (None, "is not a JSON object")
    (tmp_path / "part.json").write_text(json.dumps({"curve": [], "sampled": {}}))
    assert reproduce.load_results(str(tmp_path / "part.json")) == (None, "lacks wall_time_s, mean")
    report = reproduce.write_report(reproduce.Args(results=str(tmp_path), table_only=True), 0.0)
    err = capsys.readouterr().err
    first, second = err.splitlines()  # one line each, nothing else
    assert first.startswith(f"damaged: {cut} does not parse (JSONDecodeError: ")
    assert first.endswith("; left out of the table")
    assert second == f"damaged: {keyless} lacks a figure (KeyError: 'mean'); left out of the table"
    assert reproduce.aggregate(str(runs))["BC", "optimal"]["seeds"] == 1
    assert "1 seed per row" in report and "this invocation" not in report


def test_without_a_preset_the_presets_are_listed_and_nothing_runs(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        reproduce.main(cli.parse(reproduce.Args, []))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    for name, (seeds, iterations, _, _) in reproduce.PRESETS.items():
        assert f"--preset {name:<6} {seeds} seed" in err and reproduce.PRESET_TIMES[name] in err
    assert os.listdir(tmp_path) == []


def _curve(values, start=5000, every=5000):
    return [{"iteration": start + every * i, **{s: v for s in reproduce.SETTINGS}}
            for i, v in enumerate(values)]


def test_the_budget_rule_against_hand_made_curves():
    flat_after_10k = [_curve([0.5, 0.8, 0.81, 0.8, 0.81, 0.8, 0.82, 0.81])] * 3
    assert reproduce.budget_rule(flat_after_10k) == 10000  # rises by 0.01 from 10000 on
    rising = [_curve([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8])] * 3  # no spread: 2 SE = 0
    assert reproduce.budget_rule(rising) == 40000
    # from 20000 to 40000: +0.03 on average, seeds +0.07, +0.00, +0.02: SE 0.021 > 0.03 / 2
    noisy = [_curve([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.4 + rise]) for rise in (0.07, 0.0, 0.02)]
    assert reproduce.budget_rule(noisy) == 20000
    assert reproduce.budget_rule([_curve([0.5] * 4)]) is None  # the curve ends at 20000


def test_the_curves_preset_refines_stage_1_w_init_at_its_budget():
    args = reproduce.Args(preset="curves", results="R", data_dir="D", refine_from=20000,
                          budgets={"td3_bc": 80000})
    jobs = {job.name: job for job in reproduce.build_jobs(args)}
    assert len(jobs) == 2 + 3 * 2 * (2 + len(reproduce.ROWS))  # + the init and the refined run

    def option(job, flag):
        return job.command[job.command.index(flag) + 1]
    assert option(jobs["stage1_init-optimal-s2"], "--iterations") == "40000"
    assert option(jobs["stage1_init-optimal-s2"], "--eval-every") == "5000"
    refined = jobs["stage1_init_n20000-mediocre-s1"]
    assert option(refined, "--iterations") == "20000" and option(refined, "--eval-every") == "2500"
    assert refined.needs == ["data-mediocre", "hhim_init-mediocre-s1"]
    for name in ("horible_vrn", "hbcq"):
        job = jobs[f"{name}-mediocre-s1"]
        assert job.needs == ["data-mediocre", "stage1_init_n20000-mediocre-s1"]
        assert option(job, "--stage1") == os.path.join("R", "runs",
                                                        "stage1_init_n20000-mediocre-s1",
                                                        "checkpoint.pt")
    assert option(jobs["td3_bc-optimal-s0"], "--iterations") == "80000"
    same = reproduce.Args(preset="curves", results="R", data_dir="D", refine_from=40000)
    assert not any("_n" in job.name for job in reproduce.build_jobs(same))


def test_the_paper_preset_runs_the_chosen_budgets_and_budgets_overrides_them():
    def iterations(args):
        return {job.name.split("-")[0]: (_option(job, "--iterations"), _option(job, "--eval-every"))
                for job in reproduce.build_jobs(args) if not job.name.startswith("data-")}
    paper = iterations(reproduce.Args(preset="paper", seeds=1, results="R", data_dir="D"))
    assert reproduce.CHOSEN_BUDGETS == {"bc_vrn": 20000, "td3_bc": 20000, "hhim": 40000,
                                        "stage1": 40000, "horible_vrn": 20000, "iql": 40000}
    assert paper["bc_vrn"] == paper["td3_bc"] == ("20000", "5000")
    assert paper["iql"] == paper["hhim"] == paper["stage1"] == ("40000", "10000")
    assert paper["horible_vrn"] == ("20000", "5000")  # stage 2 refines stage 1 w init at 10000
    assert paper["bc"] == paper["hbcq"] == paper["stage1_init"] == ("10000", "2500")
    assert paper["hhim_init"] == ("2500", "625")
    override = iterations(reproduce.Args(preset="paper", seeds=1, results="R", data_dir="D",
                                         budgets={"td3_bc": 10000}))
    assert override["td3_bc"] == ("10000", "2500") and override["iql"] == ("40000", "10000")
    quick = iterations(reproduce.Args(preset="quick", seeds=1, results="R", data_dir="D"))
    assert quick["td3_bc"] == quick["iql"] == ("1000", "1000")  # only paper and ladder


def test_a_finished_run_of_another_budget_is_not_reused(tmp_path, capsys):
    _fake_run(tmp_path / "runs", "bc", "optimal", 0, [0.5] * 3, [0.5] * 3, iteration=10000)
    done = str(tmp_path / "runs" / "bc-optimal-s0" / "results.json")
    job = reproduce.Job("bc-optimal-s0", ["bc.py", "--iterations", "40000"], done)
    assert reproduce.not_reusable(job) == f"{done}: a run of 10000 iterations, this job has 40000"
    assert reproduce.not_reusable(reproduce.Job("bc-optimal-s0", ["bc.py", "--iterations",
                                                                  "10000"], done)) is None
    with pytest.raises(SystemExit) as exit_info:
        reproduce.main(reproduce.Args(preset="paper", budgets={"orl": 5}, results=str(tmp_path)))
    assert exit_info.value.code == 2 and "--budgets orl 5: a run name of bc, " in \
        capsys.readouterr().err


def test_the_budget_table_lists_the_rows_whose_curves_reach_40000(tmp_path):
    runs = tmp_path / "runs"
    for seed in range(3):
        folder = runs / f"td3_bc-optimal-s{seed}"
        folder.mkdir(parents=True)
        curve = [{"iteration": 5000 * (i + 1), "sampled": rates, "mean": rates}
                 for i, rates in enumerate({s: v for s in reproduce.SETTINGS}
                                           for v in (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8))]
        best = {s: 0.8 for s in reproduce.SETTINGS}
        json.dump({p: {"best": best, "last": best} for p in ("sampled", "mean")}
                  | {"curve": curve, "wall_time_s": 1.0}, open(folder / "results.json", "w"))
    _fake_run(runs, "bc", "optimal", 0, [0.5] * 3, [0.5] * 3)  # one evaluation: no budget
    section = "".join(reproduce.budget_section(reproduce.aggregate(str(runs))))
    assert ("| ORL | optimal | 3 | 40000 | 35000: 0.700 +- 0.000 | 40000: 0.800 +- 0.000 | "
            "+0.600 +- 0.000 / +0.400 +- 0.000 |") in section
    assert "| BC |" not in section
    report = reproduce.write_report(reproduce.Args(preset="curves", results=str(tmp_path),
                                                   table_only=True), 0.0)
    assert "## Budgets (sampled, setting 1)" in report and (tmp_path / "curves.png").exists()
    table = reproduce.write_report(reproduce.Args(preset="paper", results=str(tmp_path),
                                                  table_only=True), 0.0)
    assert "## Budgets" not in table  # Table 1's runs evaluate 4 times: not the rule's curves


def test_rows_runs_those_rows_with_the_runs_they_need(capsys):
    jobs = reproduce.build_jobs(reproduce.Args(preset="curves", results="R", data_dir="D",
                                               rows=["td3_bc", "iql"]))
    assert [job.name for job in jobs[:6]] == [
        "data-optimal", "data-mediocre", "td3_bc-optimal-s0", "iql-optimal-s0",
        "td3_bc-mediocre-s0", "iql-mediocre-s0"]
    assert len(jobs) == 2 + 3 * 2 * 2
    jobs = reproduce.build_jobs(reproduce.Args(preset="curves", results="R", data_dir="D",
                                               rows=["hbcq"], refine_from=20000))
    assert {job.name.rsplit("-", 2)[0] for job in jobs[2:]} == {
        "hhim_init", "stage1_init_n20000", "hbcq"}  # not stage 1 w init's own 40000
    jobs = reproduce.build_jobs(reproduce.Args(preset="quick", results="R", data_dir="D",
                                               rows=["stage1_init"]))
    assert [job.name for job in jobs[2:4]] == ["hhim_init-optimal-s0", "stage1_init-optimal-s0"]
    with pytest.raises(SystemExit):
        reproduce.main(reproduce.Args(preset="quick", results="R", rows=["td3bc"]))
    assert "--rows td3bc: not a row of this world; the rows are bc, bc_vrn, td3_bc" in (
        capsys.readouterr().err)


def _option(job, flag):
    return job.command[job.command.index(flag) + 1]


def test_the_ladder_preset_runs_its_rows_seed_by_seed_on_every_ladder_dataset():
    jobs = reproduce.build_jobs(reproduce.Args(preset="ladder", results="R", data_dir="D"))
    collect = [sys.executable, "collect_data.py", "--quality", "optimal"]
    assert [(job.name, job.command, job.done_file, job.needs) for job in jobs[:6]] == [
        ("data-optimal", [*collect, "--out", os.path.join("D", "optimal.npz")],
         os.path.join("D", "optimal.npz"), []),
        *((f"data-optimal-{name}", [*collect, flag, value, "--eval-episodes", "0", "--out",
                                    os.path.join("D", f"optimal-{name}.npz")],
           os.path.join("D", f"optimal-{name}.npz"), [])
          for name, flag, value in [("hl0.1", "--hl-epsilon", "0.1"),
                                    ("hl0.25", "--hl-epsilon", "0.25"),
                                    ("hl0.5", "--hl-epsilon", "0.5"),
                                    ("ll1.0625", "--ll-noise", "1.0625")]),
        ("data-mediocre", [sys.executable, "collect_data.py", "--quality", "mediocre", "--out",
                           os.path.join("D", "mediocre.npz")],
         os.path.join("D", "mediocre.npz"), [])]
    runs = ["hhim_init", "bc_vrn", "stage1_init", "horible_vrn", "hbcq", "iql"]
    # seed by seed, dataset by dataset (LADDER's order), each dataset's runs in the table's order
    assert [job.name for job in jobs[6:]] == [f"{run}-{dataset}-s{seed}" for seed in range(3)
                                             for dataset in reproduce.LADDER for run in runs]
    by_name = {job.name: job for job in jobs}
    init, stage1 = by_name["hhim_init-optimal-hl0.25-s2"], by_name["stage1_init-optimal-hl0.25-s2"]
    assert init.needs == ["data-optimal-hl0.25"] and _option(init, "--iterations") == "2500"
    assert stage1.needs == ["data-optimal-hl0.25", "hhim_init-optimal-hl0.25-s2"]
    assert _option(stage1, "--dataset") == os.path.join("D", "optimal-hl0.25.npz")
    for name in ("horible_vrn", "hbcq"):
        assert by_name[f"{name}-mediocre-s1"].needs == ["data-mediocre", "stage1_init-mediocre-s1"]
    for name in ("bc_vrn", "stage1_init", "horible_vrn", "hbcq", "iql"):  # the paper preset's
        job = by_name[f"{name}-optimal-ll1.0625-s0"]
        n = reproduce.CHOSEN_BUDGETS.get(name, 10000)
        assert [_option(job, flag) for flag in ("--iterations", "--eval-every", "--eval-episodes",
                                                "--seed")] == [str(n), str(n // 4), "10", "0"]
    assert reproduce.is_ladder_report(reproduce.Args(preset="ladder"))
    budget = reproduce.build_jobs(reproduce.Args(preset="ladder", results="R", data_dir="D",
                                                 seeds=1, budgets={"iql": 20000}))
    assert {_option(job, "--iterations") for job in budget if job.name.startswith("iql-")} == {
        "20000"}


def test_datasets_picks_a_subset_of_the_ladder_for_the_paper_preset():
    args = reproduce.Args(preset="paper", seeds=1, results="R", data_dir="D", rows=["bc"],
                          datasets=["mediocre", "optimal-hl0.25"])
    jobs = reproduce.build_jobs(args)
    assert [job.name for job in jobs] == ["data-optimal-hl0.25", "data-mediocre",  # LADDER order
                                          "bc-optimal-hl0.25-s0", "bc-mediocre-s0"]
    assert _option(jobs[2], "--dataset") == os.path.join("D", "optimal-hl0.25.npz")
    assert reproduce.is_ladder_report(args)
    table = reproduce.Args(preset="paper", results="R", data_dir="D",
                           datasets=["mediocre", "optimal"])
    assert not reproduce.is_ladder_report(table)
    assert [(job.name, job.command) for job in reproduce.build_jobs(table)] == [
        (job.name, job.command)
        for job in reproduce.build_jobs(reproduce.Args(preset="paper", results="R", data_dir="D"))]
    parsed = cli.parse(reproduce.Args, ["--preset", "paper", "--datasets", "optimal-hl0.5",
                                        "mediocre"])
    assert reproduce.chosen_datasets(parsed) == ("optimal-hl0.5", "mediocre")


def test_datasets_of_no_ladder_or_in_another_world_are_refused(tmp_path, capsys):
    for args, message in [
            (reproduce.Args(preset="paper", datasets=["optimal", "hl0.1", "noisy"]),
             "--datasets hl0.1 noisy: not a dataset of the ladder; the datasets are optimal, "
             "optimal-hl0.1, optimal-hl0.25, optimal-hl0.5, optimal-ll1.0625, mediocre"),
            (reproduce.Args(preset="ladder", world="pointmaze-large"),
             "--world pointmaze-large: the ladder's datasets (--datasets, --preset ladder) are "
             "collected in pointmazenav only"),
            (reproduce.Args(preset="quick", world="pointmaze-large", datasets=["optimal"]),
             "--world pointmaze-large: the ladder's datasets (--datasets, --preset ladder) are "
             "collected in pointmazenav only")]:
        args.results = str(tmp_path / "results")
        with pytest.raises(SystemExit) as exit_info:
            reproduce.main(args)
        assert exit_info.value.code == 2
        assert capsys.readouterr().err == f"error: {message}\n"
    assert os.listdir(tmp_path) == []


def test_a_table_run_split_by_dataset_reports_both_datasets_in_table1(tmp_path):
    """--datasets optimal alone (one part of a table run split over machines) rebuilds table1.md
    from every finished run of both datasets, not a ladder report of one."""
    runs = tmp_path / "runs"
    for seed, (optimal, mediocre) in enumerate([(0.9, 0.3), (0.7, 0.5)]):
        _fake_run(runs, "bc", "optimal", seed, [optimal] * 3, [optimal] * 3)
        _fake_run(runs, "bc", "mediocre", seed, [mediocre] * 3, [mediocre] * 3)
    args = reproduce.Args(preset="paper", results=str(tmp_path), table_only=True,
                          datasets=["optimal"], rows=["bc"])
    assert not reproduce.is_ladder_report(args)
    report = reproduce.write_report(args, 0.0)
    assert (tmp_path / "table1.md").exists() and not (tmp_path / "ladder.md").exists()
    assert "Command: `python reproduce.py --preset paper --rows bc` (the tables" in report
    bc = next(line for line in report.split('## Protocol "mean"')[0].splitlines()
              if line.startswith("| BC |"))
    assert "0.800 +- 0.100" in bc and "0.400 +- 0.100" in bc  # optimal's and mediocre's cells


def test_the_ladder_report_reads_the_datasets_success_and_pairs_stage_2_by_seed(tmp_path, capsys):
    data_dir, results = tmp_path / "data", tmp_path / "results"
    data_dir.mkdir()
    for name, rate in [("optimal", 0.95), ("optimal-hl0.1", 0.8), ("optimal-hl0.5", 0.5),
                       ("optimal-ll1.0625", 0.6), ("mediocre", 0.4)]:  # optimal-hl0.25: missing
        np.savez(data_dir / f"{name}.npz", meta=json.dumps({"success_rate": rate}))
    runs = results / "runs"
    # per seed on optimal-hl0.1: stage 1 w init best, last; HORIBLe-VRN best, last
    for seed, (s1_best, s1_last, best, last) in enumerate([(0.8, 0.6, 0.8, 0.7),
                                                            (0.9, 0.7, 0.9, 0.9)]):
        _fake_run(runs, "stage1_init", "optimal-hl0.1", seed, [s1_best] * 3, [s1_last] * 3)
        _fake_run(runs, "horible_vrn", "optimal-hl0.1", seed, [best] * 3, [last] * 3)
        _fake_run(runs, "bc_vrn", "optimal-hl0.5", seed, [0.3 + 0.2 * seed, 0.0, 0.1], [0.0] * 3)
    reproduce.main(reproduce.Args(preset="ladder", table_only=True, results=str(results),
                                  data_dir=str(data_dir)))
    report = capsys.readouterr().out
    assert (results / "ladder.md").read_text() + "\n" == report
    assert (results / "ladder.png").exists() and not (results / "table1.md").exists()
    assert report.startswith("# The data-quality ladder\n\nCommand: `python reproduce.py --preset "
                             "ladder` (the tables rebuilt from its finished runs by --table-only); "
                             "2 seeds per row;")
    sampled, mean = report.split('## Protocol "mean"')
    assert '## Protocol "sampled" (the headline): best policies' in sampled
    ladder = sampled.split("### Stage 2")[0].splitlines()
    assert ("| dataset | data | BC VRN 1 | BC VRN 3 | Stage 1, w init 1 | Stage 1, w init 3 | "
            "HORIBLe-VRN 1 | HORIBLe-VRN 3 | HBCQ 1 | HBCQ 3 | IQL 1 | IQL 3 |") in ladder
    assert [line.split(" | ")[0] for line in ladder[ladder.index("|---" * 12 + "|") + 1:]
            if line] == [f"| {name}" for name in reproduce.LADDER]
    no_runs = " | ".join(["-"] * 10) + " |"  # the runs of optimal-hl0.1 are not optimal's
    assert f"| optimal | 0.950 | {no_runs}" in ladder
    assert f"| optimal-hl0.25 | - | {no_runs}" in ladder
    assert "| optimal-hl0.5 | 0.500 | 0.400 +- 0.100 | 0.100 +- 0.000 | - |" in sampled
    assert "| optimal-hl0.5 | 0.500 | 0.200 +- 0.050 | 0.050 +- 0.000 | - |" in mean
    assert ("| optimal-hl0.1 | 0.800 | - | - | 0.850 +- 0.050 | 0.850 +- 0.050 | 0.850 +- 0.050 "
            "| 0.850 +- 0.050 | - |") in sampled
    assert ("| optimal-hl0.1 | HORIBLe-VRN last - stage 1 w init last (its start) | 2 | "
            "+0.150 +- 0.050: holds | +0.150 +- 0.050: holds | +0.150 +- 0.050: holds |") in sampled
    assert ("| optimal-hl0.1 | HORIBLe-VRN best - stage 1 w init last | 2 | +0.200 +- 0.000, "
            "no spread over seeds: no verdict |") in sampled
    assert "(mean, paired by seed)" in mean and "| 2 | +0.075 +- 0.025: holds |" in mean
    assert reproduce.dataset_success(str(data_dir / "optimal-hl0.25.npz")) is None


def test_the_ladder_shares_table_1s_folder_and_shows_its_seeds_0_to_2(tmp_path, monkeypatch,
                                                                     capsys):
    """The ladder preset's optimal and mediocre runs are the paper preset's: in Table 1's
    folder they are done already, and its report shows their first 3 seeds and sums their times."""
    monkeypatch.chdir(tmp_path)
    runs = tmp_path / "results" / "runs"
    for seed in range(5):  # Table 1's seeds
        _fake_run(runs, "bc_vrn", "optimal", seed, [0.1 * seed] * 3, [0.0] * 3)
    _fake_run(runs, "bc", "optimal", 0, [0.9] * 3, [0.9] * 3)  # a row the ladder has not
    _fake_run(runs, "bc_vrn", "optimal-s0-copy", 0, [0.9] * 3, [0.9] * 3)  # no seed number
    reproduce.main(reproduce.Args(preset="ladder", table_only=True))
    report = (tmp_path / "results" / "ladder.md").read_text()
    assert "ladder` (the tables rebuilt from its finished runs by --table-only); 3 seeds" in report
    assert "(the HHIM initialisations included) 3.0 min." in report  # 3 runs of 60 s each
    assert "| optimal | - | 0.100 +- 0.058 | 0.100 +- 0.058 | - |" in report
    assert not (tmp_path / "results" / "table1.md").exists()
    table = reproduce.aggregate(str(runs), datasets=("optimal",))
    assert table["BC VRN", "optimal"]["seeds"] == 5  # every seed without a cap
    assert table["BC VRN", "optimal"]["wall_time_s"] == 300.0
    jobs = reproduce.build_jobs(reproduce.Args(preset="ladder", results="results", data_dir="."))
    paper = {job.name: job.command for job in reproduce.build_jobs(
        reproduce.Args(preset="paper", results="results", data_dir="."))}
    shared = [job for job in jobs if job.name in paper]
    assert len(shared) == 3 * 2 * 6 + 2  # 3 seeds x 2 datasets x 6 runs, and both datasets
    assert all(job.command == paper[job.name] for job in shared)
    capsys.readouterr()


def test_a_finished_run_without_the_checkpoint_a_job_needs_runs_again(tmp_path, capsys):
    """Table 1's runs keep results.json, not checkpoint.pt: stage 2 on them needs stage 1 w init
    again, and that run its HHIM init, unless their checkpoints are there."""
    def jobs():
        return {job.name: job for job in reproduce.build_jobs(reproduce.Args(
            preset="smoke", results=str(tmp_path), data_dir="D", rows=["horible_vrn"]))}
    for name in ("hhim_init", "stage1_init"):
        _fake_run(tmp_path / "runs", name, "optimal", 0, [0.5] * 3, [0.5] * 3)
    graph = jobs()
    reproduce.rerun_for_missing_checkpoints(list(graph.values()))
    assert [name for name, job in graph.items() if job.rerun] == [
        "hhim_init-optimal-s0", "stage1_init-optimal-s0"]
    start = tmp_path / "runs" / "stage1_init-optimal-s0"
    assert (f"stage1_init-optimal-s0 is finished but has no {start / 'checkpoint.pt'}, which "
            f"horible_vrn-optimal-s0 needs: it runs again") in capsys.readouterr().out
    (tmp_path / "runs" / "hhim_init-optimal-s0" / "checkpoint.pt").write_bytes(b"")
    graph = jobs()
    reproduce.rerun_for_missing_checkpoints(list(graph.values()))
    assert [name for name, job in graph.items() if job.rerun] == ["stage1_init-optimal-s0"]
    _fake_run(tmp_path / "runs", "horible_vrn", "optimal", 0, [0.5] * 3, [0.5] * 3)
    graph = jobs()  # stage 2 finished: nothing needs a checkpoint
    reproduce.rerun_for_missing_checkpoints(list(graph.values()))
    assert not any(job.rerun for job in graph.values())
    status = reproduce.execute([graph["stage1_init-optimal-s0"]], submit=None)
    assert status == {"stage1_init-optimal-s0": "done"}
