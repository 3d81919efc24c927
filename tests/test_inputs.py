"""Inputs that cannot hurt a run: out-of-range numbers, outputs that cannot be written, finished
run folders, and a table with nothing to tabulate; each a one-line error with exit status 2."""

import dataclasses
import os
import sys
import types
import typing

import pytest

import bc
import cli
import collect_data
import dataset_io
import export_minari
import harness
import hbcq
import hhim
import horible_stage1
import horible_stage2
import iql
import plot_options
import reproduce
import select_collectors
import td3_bc
import train_collector
from conftest import ROOT, run_script

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import bench  # noqa: E402
import collector_premise  # noqa: E402
import levers  # noqa: E402
import q_fit  # noqa: E402
import row_ablations  # noqa: E402

MODULES = [bc, td3_bc, iql, hhim, horible_stage1, horible_stage2, hbcq, collect_data, plot_options,
           reproduce, export_minari, bench, train_collector, select_collectors, row_ablations,
           collector_premise, q_fit, levers]


def _refused(call, capsys) -> str:
    """The one-line error of `call()`, which must exit with status 2."""
    with pytest.raises(SystemExit) as exit_info:
        call()
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and error.count("\n") == 1, error
    return error.strip()[len("error: "):]


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.__name__)
def test_every_numeric_argument_has_a_range(module):
    hints = typing.get_type_hints(module.Args)  # Annotated[X, ...] -> X

    def is_numeric(hint) -> bool:  # int, float, or either | None
        if typing.get_origin(hint) in (typing.Union, types.UnionType):
            return bool({int, float} & set(typing.get_args(hint)))
        return hint in (int, float)
    numeric = {f.name for f in dataclasses.fields(module.Args) if is_numeric(hints[f.name])}
    if module is td3_bc:  # an int, a float, and an Annotated float | None are all found
        assert {"iterations", "alpha", "gamma"} <= numeric
    assert numeric == set(getattr(module.Args, "RANGES", {})), module.__name__


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.__name__)
def test_help_opens_with_the_scripts_purpose_and_shows_one_default_per_option(module, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.parse(module.Args, ["--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # the help's words, unwrapped
    purpose = cli.purpose(module.Args)
    assert purpose and purpose == " ".join(module.__doc__.split("\n\n")[0].split())
    assert text.startswith("usage: ") and purpose in text.split("╭")[0], text[:300]
    assert "(default: None)" not in text and "{None}" not in text


def test_the_purpose_is_the_module_docstrings_first_paragraph():
    assert cli.purpose(bc.Args) == ('Behavioural cloning, the flat "BC" and "BC VRN" rows of '
                                    "Table 1 (Sect. 5.3).")


BAD_NUMBERS = [
    (bc, ["--iterations", "-5"], "--iterations -5: must be >= 1"),
    (iql, ["--expectile", "1.5"], "--expectile 1.5: must be in [0.5, 1]"),
    (bc, ["--eval-every", "0"], "--eval-every 0: must be >= 1"),
    (bc, ["--batch-size", "0"], "--batch-size 0: must be >= 1"),
    (bc, ["--eval-episodes", "0"], "--eval-episodes 0: must be >= 1"),
    (hhim, ["--eval-layouts", "13"], "--eval-layouts 13: must be in [1, 12]"),
    (bc, ["--seed", "-1"], "--seed -1: must be >= 0"),
    (bc, ["--learning-rate", "0"], "--learning-rate 0.0: must be > 0"),
    (td3_bc, ["--learning-rate", "inf"], "--learning-rate inf: must be > 0"),
    (td3_bc, ["--tau", "0"], "--tau 0.0: must be in (0, 1]"),
    (td3_bc, ["--gamma", "1.5"], "--gamma 1.5: must be in [0, 1]"),
    (td3_bc, ["--policy-delay", "0"], "--policy-delay 0: must be >= 1"),
    (td3_bc, ["--policy-noise", "nan"], "--policy-noise nan: must be >= 0"),
    (hhim, ["--learning-rate", "-0.001"], "--learning-rate -0.001: must be > 0"),
    (horible_stage1, ["--learning-rate-ll", "0"], "--learning-rate-ll 0.0: must be > 0"),
    (horible_stage1, ["--k-hl", "0"], "--k-hl 0: must be >= 1"),
    (horible_stage1, ["--accuracy-segments", "0"], "--accuracy-segments 0: must be >= 1"),
    (horible_stage2, ["--threshold", "1.5"], "--threshold 1.5: must be in [0, 1]"),
    (hbcq, ["--tau", "2"], "--tau 2.0: must be in (0, 1]"),
    (hbcq, ["--batch-size", "-64"], "--batch-size -64: must be >= 1"),
    (collect_data, ["--rollouts-per-pair", "0"], "--rollouts-per-pair 0: must be >= 1"),
    (collect_data, ["--pairs-per-layout", "0"], "--pairs-per-layout 0: must be >= 1"),
    (collect_data, ["--batch", "0"], "--batch 0: must be >= 1"),
    (collect_data, ["--eval-episodes", "-1"], "--eval-episodes -1: must be >= 0"),
    (plot_options, ["--checkpoint", "x.pt", "--steps", "0"], "--steps 0: must be >= 1"),
    (reproduce, ["--seeds", "0"], "--seeds 0: must be >= 1"),
    (reproduce, ["--workers", "0"], "--workers 0: must be >= 1"),
    (train_collector, ["--total-steps", "0"], "--total-steps 0: must be >= 1"),
    (train_collector, ["--hl-gamma", "1.5"], "--hl-gamma 1.5: must be in [0, 1]"),
    (select_collectors, ["--run", "x", "--mediocre-success", "1.5"],
     "--mediocre-success 1.5: must be in [0, 1]"),
    (q_fit, ["--holdout-episodes", "0"], "--holdout-episodes 0: must be >= 1"),
    (bench, ["--seconds", "0"], "--seconds 0.0: must be > 0"),
    (bench, ["--torch-threads", "-1"], "--torch-threads -1: must be >= 0"),
]


@pytest.mark.parametrize("module, argv, message", BAD_NUMBERS,
                         ids=[f"{m.__name__} {' '.join(a)}" for m, a, _ in BAD_NUMBERS])
def test_out_of_range_number_is_refused(module, argv, message, capsys):
    assert _refused(lambda: cli.parse(module.Args, argv), capsys) == message


def test_the_bounds_themselves_are_accepted():
    args = cli.parse(td3_bc.Args, ["--tau", "1", "--gamma", "0", "--alpha", "0", "--seed", "0",
                                   "--iterations", "1", "--policy-noise", "0"])
    assert (args.tau, args.gamma, args.alpha, args.iterations) == (1.0, 0.0, 0.0, 1)
    assert cli.parse(collect_data.Args, ["--pairs-per-layout", "25"]).pairs_per_layout == 25
    assert cli.parse(reproduce.Args, []).seeds is None  # unset: the preset's


def test_the_cli_ends_without_a_traceback_and_writes_nothing(tmp_path):
    result = run_script("bc.py", "--iterations", "-5", "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert result.stderr == "error: --iterations -5: must be >= 1\n"
    assert not (tmp_path / "run").exists()


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "a_file"
    path.write_text("not a folder")
    return path


def test_unwritable_outputs_are_refused_before_any_work(a_file, tmp_path, capsys):
    """Each output under a regular file; the inputs do not exist, so the output is checked first."""
    missing = str(tmp_path / "missing")
    calls = {
        "bc.py --out": (lambda: bc.main(bc.Args(dataset=missing, out=str(a_file / "run"))),
                        f"--out {a_file / 'run'}: {a_file} is not a directory"),
        "horible_stage2.py --out": (
            lambda: horible_stage2.main(horible_stage2.Args(dataset=missing, stage1=missing,
                                                            out=str(a_file / "run"))),
            f"--out {a_file / 'run'}: {a_file} is not a directory"),
        "collect_data.py --out": (
            lambda: collect_data.main(collect_data.Args(out=str(a_file / "x.npz"))),
            f"--out {a_file / 'x.npz'}: no such directory {a_file}"),
        "collect_data.py --out DIRECTORY": (
            lambda: collect_data.main(collect_data.Args(out=str(tmp_path))),
            f"--out {tmp_path}: is a directory"),
        "plot_options.py --out": (
            lambda: plot_options.main(plot_options.Args(checkpoint=missing,
                                                        out=str(a_file / "x.png"))),
            f"--out {a_file / 'x.png'}: no such directory {a_file}"),
        "reproduce.py --results": (
            lambda: reproduce.main(reproduce.Args(preset="quick", results=str(a_file / "results"))),
            f"--results {a_file / 'results'}: {a_file} is not a directory"),
    }
    for name, (call, message) in calls.items():
        assert _refused(call, capsys) == message, name


def test_an_unwritable_minari_store_is_refused(a_file, monkeypatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(a_file / "store"))
    assert _refused(lambda: dataset_io.check_minari_name("horible/x-v0", "--minari"), capsys) == (
        f"--minari horible/x-v0: the Minari store {a_file / 'store'}: {a_file} is not a directory")


@pytest.mark.parametrize("finished", [["results.json"], ["checkpoint.pt"],
                                      ["checkpoint.pt", "results.json"]])
def test_a_finished_run_is_not_replaced(tmp_path, capsys, finished):
    out = tmp_path / "bc-optimal-s0"
    out.mkdir()
    for name in finished:
        (out / name).write_text("the first run")
    args = harness.TrainArgs(out=str(out))
    assert _refused(lambda: harness.Run("bc", args), capsys) == (
        f"{out} holds a finished run ({', '.join(finished)}): pass --overwrite to replace it, "
        "or another --out")
    assert all((out / name).read_text() == "the first run" for name in finished)
    harness.Run("bc", dataclasses.replace(args, overwrite=True))  # allowed with --overwrite


def test_the_cli_refuses_a_finished_run_before_loading_the_dataset(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "results.json").write_text("{}")
    result = run_script("bc.py", "--dataset", str(tmp_path / "missing.npz"), "--out", str(out))
    assert result.returncode == 2
    assert result.stderr == (f"error: {out} holds a finished run (results.json): pass "
                             "--overwrite to replace it, or another --out\n")
    assert (out / "results.json").read_text() == "{}"


def test_default_run_folder_and_a_folder_without_a_finished_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run = harness.Run("bc_vrn", harness.TrainArgs(dataset="minari:horible/optimal-v0", seed=3))
    assert run.out == os.path.join("runs", "bc_vrn-optimal-v0-s3")
    assert not os.path.exists("runs")  # made at the first log, not before
    (tmp_path / "log_only").mkdir()
    (tmp_path / "log_only" / "bc-optimal-s0.log").write_text("a failed attempt's log")
    harness.Run("bc", harness.TrainArgs(out=str(tmp_path / "log_only")))  # nothing finished there


def test_table_only_with_nothing_to_tabulate(tmp_path, capsys):
    (tmp_path / "runs" / "bc-optimal-s0").mkdir(parents=True)  # a run that never finished
    args = reproduce.Args(results=str(tmp_path), table_only=True)
    assert _refused(lambda: reproduce.main(args), capsys) == (
        f"--table-only: no finished runs (RUN/results.json) in {tmp_path / 'runs'} to tabulate")
    assert not (tmp_path / "table1.md").exists()


def test_reproduce_starts_unfinished_jobs_with_overwrite():
    """A job is done when its results.json exists; any other is started with --overwrite, so that
    a failed attempt's checkpoint.pt does not block the retry."""
    jobs = reproduce.build_jobs(reproduce.Args(preset="smoke", results="R", data_dir="D"))
    trains = [job for job in jobs if not job.name.startswith("data-")]
    assert trains and all("--overwrite" in job.command for job in trains)
    assert all(job.done_file.endswith("results.json") for job in trains)


def test_an_option_that_would_do_nothing_is_refused(capsys):
    assert _refused(lambda: bc.main(cli.parse(bc.Args, ["--vrn-residual"])), capsys) == (
        "--vrn-residual changes the VRN of --arch vrn; --arch mlp has none")
    assert _refused(lambda: td3_bc.main(cli.parse(td3_bc.Args, ["--checkpoint", "x.pt"])),
                    capsys) == "--checkpoint is what --eval-only evaluates; a training run takes none"


def test_a_docstrings_indented_lines_join_into_one_paragraph_in_help():
    from tyro import _strings
    cli.parse(cli.Range, [])  # any dataclass: parse installs the joining
    assert _strings.remove_single_line_breaks(
        "the first line\n    (the second) line\n\n    a new paragraph") == (
        "the first line (the second) line\n\na new paragraph")
