"""Table 1 end to end: datasets, every row on both datasets for N seeds, tables, plots, verdicts.

Each (algorithm, dataset, seed) run is an independent job with its own folder under
RESULTS/runs/; a job is done when its results.json exists, so an interrupted run resumes where it
stopped, and a failed job is reported without stopping the others (only the jobs that need it are
skipped; the table is still written, and the command then exits with status 1); a job that is
not done starts with --overwrite, replacing what a failed attempt left. A finished run whose
results.json does not parse or lacks its figures (a cut copy, a full disk) is not done: it is moved
aside to results.json.damaged, named in one line, and its job runs again; --table-only names it and
leaves it out. Finished datasets and runs made under other physics (their recorded world) are
refused before anything runs.
Jobs run in local processes (`--workers`), or on a Dask cluster (`--dask ADDRESS`,
`pip install -e ".[cluster]"`; the results folder must then be on a filesystem the workers share).
Every evaluation runs both protocols (evaluation.PROTOCOLS); table1.md holds one Table 1 per
protocol, the headline ("sampled") first, each with its fidelity figures and verdicts, and, in
the curves preset, for the rows whose curves reach 40000 iterations, the budget that
`budget_rule` chooses on them.
`--world pointmaze-large` (or medium, umaze) makes the same table in a Gymnasium-Robotics PointMaze
world, on datasets collected there, for the rows of WORLD_ROWS and without the paper's values.
`--preset ladder` (or `--datasets NAME ...` naming one of them) runs the rows on the data-quality
ladder, the datasets of LADDER (the optimal collector with HL or LL noise, and the mediocre one),
and writes ladder.md and ladder.png (best policies against each dataset's own success rate)
instead of table1.md.

    python reproduce.py                           # lists the presets with their times, runs none
    python reproduce.py --preset quick            # all rows, 1 seed, short runs
    python reproduce.py --preset paper            # 10 seeds, Table 1's iterations
    python reproduce.py --preset curves           # 3 seeds to 40000: the curves that choose budgets
    python reproduce.py --preset curves --refine-from 20000   # stage 2 and HBCQ refine that run
    python reproduce.py --preset paper --budgets td3_bc 40000 # a row's own iterations
    python reproduce.py --table-only              # rebuild the tables and plots from finished runs
    python reproduce.py --world pointmaze-large --preset quick --seeds 3   # the PointMaze table
    python reproduce.py --preset ladder           # 5 rows, 6 datasets, 3 seeds
"""

from __future__ import annotations

import itertools
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import Annotated, ClassVar, Literal

import numpy as np

import checkpoints
import cli
import common
import worlds
from evaluation import PROTOCOLS

ROOT = os.path.dirname(os.path.abspath(__file__))
DATASETS = ("optimal", "mediocre")  # Table 1's
# the data-quality ladder: dataset name -> its collect_data.py arguments (DATA_DIR/NAME.npz)
LADDER = {
    "optimal": ["--quality", "optimal"],
    "optimal-hl0.1": ["--quality", "optimal", "--hl-epsilon", "0.1", "--eval-episodes", "0"],
    "optimal-hl0.25": ["--quality", "optimal", "--hl-epsilon", "0.25", "--eval-episodes", "0"],
    "optimal-hl0.5": ["--quality", "optimal", "--hl-epsilon", "0.5", "--eval-episodes", "0"],
    "optimal-ll1.0625": ["--quality", "optimal", "--ll-noise", "1.0625", "--eval-episodes", "0"],
    "mediocre": ["--quality", "mediocre"],
}
# the ladder datasets that ladder.png draws apart from its line through the HL-noise datasets,
# each with its marker
LADDER_MARKERS = {"optimal-ll1.0625": "s", "mediocre": "^"}
LADDER_ROWS = ("bc_vrn", "stage1_init", "horible_vrn", "hbcq", "iql")  # the ladder preset's
SETTINGS = ("setting_1", "setting_2", "setting_3")
# Table 1 row -> (run name, script and its own arguments, iteration key, the run it needs)
ROWS = {
    "BC": ("bc", ["bc.py", "--arch", "mlp"], "flat", None),
    "BC VRN": ("bc_vrn", ["bc.py", "--arch", "vrn"], "flat", None),
    "ORL": ("td3_bc", ["td3_bc.py"], "flat", None),
    "HHIM": ("hhim", ["hhim.py"], "hierarchical", None),
    "Stage 1": ("stage1", ["horible_stage1.py"], "hierarchical", None),
    "Stage 1, w init": ("stage1_init", ["horible_stage1.py", "--init"], "hierarchical", "hhim_init"),
    "HORIBLe-VRN": ("horible_vrn", ["horible_stage2.py", "--stage1"], "refinement", "stage1_init"),
    "HBCQ": ("hbcq", ["hbcq.py", "--stage1"], "refinement", "stage1_init"),
    "IQL": ("iql", ["iql.py"], "flat", None),
}
BEYOND_PAPER = ("IQL",)  # rows with no paper value, left out of the fidelity figures
PAPER_ROWS = tuple(row for row in ROWS if row not in BEYOND_PAPER)
# the rows run in a world other than PointMazeNav-v0: the flat rows, HHIM, and HORIBLe-VRN with
# the stage 1 it refines
WORLD_ROWS = ("BC", "BC VRN", "ORL", "HHIM", "Stage 1, w init", "HORIBLe-VRN")


def table_rows(world: str) -> tuple:
    """The rows run and tabulated in `world`: every row of ROWS in PointMazeNav-v0, WORLD_ROWS in
    another world."""
    return tuple(ROWS) if world == worlds.DEFAULT_WORLD else WORLD_ROWS


# preset -> (seeds, iterations per kind, --eval-every divisor, --eval-episodes). The paper's
# footnote 2 gives N_iter = 10000 for BC (VRN), HHIM and stage 1, and none for TD3+BC, stage 2
# and HBCQ (CHOSEN_BUDGETS, below, where their curves chose otherwise); 2500 is the HHIM
# initialisation of stage 1 w init.
PRESETS = {
    "quick": (1, {"flat": 1000, "hierarchical": 750, "init": 250, "refinement": 750}, 1, 5),
    "paper": (10, {"flat": 10000, "hierarchical": 10000, "init": 2500, "refinement": 10000}, 4, 10),
    "smoke": (1, {"flat": 4, "hierarchical": 4, "init": 4, "refinement": 4}, 1, 1),  # for tests
    # the learning curves that choose each row's budget (BUDGET_CANDIDATES): an evaluation every
    # 5000 iterations up to 40000
    "curves": (3, {"flat": 40000, "hierarchical": 40000, "init": 2500, "refinement": 40000}, 8,
               10),
}
PRESETS["ladder"] = (3, *PRESETS["paper"][1:])  # the LADDER datasets, as the paper preset
# the iterations of the rows whose budget `budget_rule` chose on the curves preset's runs, where it
# is not the paper preset's (docs/results.md, "Budgets: the learning curves"); the paper and ladder
# presets run them, --budgets overrides them
CHOSEN_BUDGETS = {"bc_vrn": 20000, "td3_bc": 20000, "hhim": 40000, "stage1": 40000,
                  "horible_vrn": 20000, "iql": 40000}
# what each preset costs on a 2-core CPU, two jobs at a time (docs/benchmarks.md)
PRESET_TIMES = {"quick": "10-30 min, datasets collected included",
                "paper": "about 26 h (50.5 h of job time, the sum in table1.md's header)",
                "smoke": "minutes, most of them collecting the datasets (a check that everything "
                         "runs)",
                "curves": "several days (4 times the paper preset's iterations, 3 seeds)",
                "ladder": "about 6 h (11.5 h of job time on its four own datasets, the sum of "
                          "its runs' wall times) beside Table 1's finished runs, whose optimal "
                          "and mediocre seeds 0-2 it shares; about 9 h without them"}


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"seeds": cli.AT_LEAST_1, "workers": cli.AT_LEAST_1,
                              "refine_from": cli.AT_LEAST_1}
    preset: Annotated[Literal["quick", "paper", "smoke", "curves", "ladder"] | None,
                      cli.unset("{quick,paper,smoke,curves,ladder}")] = None
    """quick: 1 seed, short runs (1000 iterations flat, 750 hierarchical), one evaluation at the end
    with 5 episodes per layout; paper: 10 seeds, 10000 iterations per row (the paper's N_iter for
    BC, BC VRN, HHIM and stage 1; the paper gives none for TD3+BC, stage 2 and HBCQ) but the
    budgets that the rows' curves chose, and 2500 for the HHIM initialisation of stage 1 w init;
    smoke: 4 iterations (a check that everything runs, used by the tests); curves: 3 seeds, 40000
    iterations, an evaluation every 5000, the learning curves that choose each row's budget
    (budget_rule); ladder: the data-quality ladder, 3 seeds of the paper preset's runs of BC VRN,
    stage 1 w init, HORIBLe-VRN, HBCQ and IQL on every LADDER dataset, reported in ladder.md and
    ladder.png, in Table 1's folder: its runs on optimal and mediocre are Table 1's seeds 0-2.
    Required unless --table-only (which then reads the paper preset's folder): without it, the
    presets are listed with their budgets and times"""
    seeds: Annotated[int | None, cli.unset("INT")] = None
    """override the preset's number of seeds"""
    world: worlds.WorldName = worlds.DEFAULT_WORLD
    """the world of every dataset and run: pointmazenav (PointMazeNav-v0, Table 1 against the
    paper's), or a Gymnasium-Robotics PointMaze maze (BC, BC VRN, TD3+BC, HHIM, stage 1 w init
    and HORIBLe-VRN; no paper values)"""
    results: Annotated[str | None, cli.unset("PATH")] = None
    """results folder: runs/ (one folder per job), table1.md (ladder.md), plots (default: results
    for the paper and ladder presets, whose runs are the same commands, results/PRESET for
    another, so that presets of other runs never mix; under results/WORLD in another world)"""
    data_dir: str = "."
    """where the datasets are (collected there when missing): NAME.npz for each of --datasets,
    or WORLD-optimal.npz and WORLD-mediocre.npz in another world"""
    datasets: Annotated[list[str], cli.unset("[NAME [NAME ...]]")] = field(default_factory=list)
    """run and report on these datasets: optimal, optimal-hl0.1, optimal-hl0.25, optimal-hl0.5
    (the optimal collector with that --hl-epsilon), optimal-ll1.0625 (with that --ll-noise),
    mediocre (default: optimal and mediocre; with --preset ladder, all six). With any but optimal
    and mediocre, the report is ladder.md and ladder.png; else table1.md, which shows both of them
    (a run split by dataset, one part after the other, gives the whole table); PointMazeNav-v0
    only"""
    workers: int = max(1, len(os.sched_getaffinity(0)))
    """jobs run in parallel on this machine, each with torch limited to one thread"""
    dask: Annotated[str | None, cli.unset("ADDRESS")] = None
    """run the jobs on this Dask scheduler address instead ("local": an in-process cluster)"""
    table_only: bool = False
    """only rebuild the tables and plots from the finished runs"""
    mlp_input: Literal["relative", "paper"] = "relative"
    """the MLP input of every row (the training scripts' --mlp-input); finished runs of the
    other form are refused"""
    extra: str = ""
    """extra arguments for every training job, one string (e.g. --extra="--batch-size 32")"""
    budgets: dict[str, int] = field(default_factory=dict)
    """iterations of a row other than the preset's, by run name (bc, bc_vrn, td3_bc, hhim,
    stage1, stage1_init, horible_vrn, hbcq, iql, hhim_init), e.g. --budgets td3_bc 40000 hbcq
    20000"""
    rows: Annotated[list[str], cli.unset("[NAME [NAME ...]]")] = field(default_factory=list)
    """run only these rows, by run name (as --budgets), with the runs they need: stage 2 and HBCQ
    the stage 1 w init run they refine, that run its HHIM init (default: every row; with --preset
    ladder, bc_vrn stage1_init horible_vrn hbcq iql)"""
    refine_from: Annotated[int | None, cli.unset("INT")] = None
    """iterations of the stage 1 w init run whose final checkpoint stage 2 and HBCQ refine (Alg.
    2, l. 12); default: the stage 1 w init row's own run. Another count makes it a job of its
    own, stage1_init_nN (the curves preset: stage 2 refines stage 1 w init at its budget)"""


@dataclass
class Job:
    name: str  # e.g. "bc_vrn-optimal-s0"; its folder is RESULTS/runs/NAME
    command: list
    done_file: str  # the job is done when this file exists
    needs: list = field(default_factory=list)  # names of the jobs it needs
    rerun: bool = False  # finished, but runs again (rerun_for_missing_checkpoints)


def chosen_budgets(preset: str | None) -> dict:
    """The CHOSEN_BUDGETS that `preset` runs: the paper and ladder presets', no other's."""
    return CHOSEN_BUDGETS if preset in ("paper", "ladder") else {}


def iterations_of(args: Args, name: str, kind: str) -> int:
    """A run's iterations: its --budgets, else its chosen_budgets, else the preset's of its kind."""
    return args.budgets.get(name, chosen_budgets(args.preset).get(
        name, PRESETS[args.preset or "paper"][1][kind]))


def report_seeds(args: Args) -> int | None:
    """The seeds that run and that a report shows, 0 to this - 1: --seeds, else the preset's
    (None, without a preset: every finished seed). The ladder's optimal and mediocre cells are so
    Table 1's seeds 0-2 alone."""
    return args.seeds or (PRESETS[args.preset][0] if args.preset else None)


def refined_run(args: Args) -> str:
    """The run name of the stage 1 w init runs that stage 2 and HBCQ refine: the row's own
    (stage1_init), or stage1_init_nN for a --refine-from N other than the row's iterations."""
    own = iterations_of(args, "stage1_init", "hierarchical")
    return ("stage1_init" if args.refine_from in (None, own)
            else f"stage1_init_n{args.refine_from}")


def chosen_datasets(args: Args) -> tuple:
    """The datasets that the jobs run on (and a ladder report shows), in LADDER's order:
    --datasets, else every LADDER dataset for the ladder preset, else Table 1's."""
    if args.datasets:
        return tuple(name for name in LADDER if name in args.datasets)
    return tuple(LADDER) if args.preset == "ladder" else DATASETS


def chosen_runs(args: Args) -> list[str]:
    """The run names of the rows that run (without the runs they need): --rows, else
    LADDER_ROWS for the ladder preset, else every row of the world."""
    if args.rows:
        return args.rows
    return list(LADDER_ROWS) if args.preset == "ladder" else [ROWS[row][0]
                                                              for row in table_rows(args.world)]


def dataset_paths(args: Args) -> dict[str, str]:
    """{dataset: its .npz in --data-dir} of chosen_datasets (WORLD-NAME.npz in another world)."""
    prefix = "" if args.world == worlds.DEFAULT_WORLD else f"{args.world}-"
    return {dataset: os.path.join(args.data_dir, f"{prefix}{dataset}.npz")
            for dataset in chosen_datasets(args)}


def is_ladder_report(args: Args) -> bool:
    """Whether the report is ladder.md and ladder.png (the ladder preset, or a dataset other than
    Table 1's two) instead of table1.md and its plots, which show both of Table 1's datasets
    whichever of them --datasets ran."""
    return args.preset == "ladder" or not set(chosen_datasets(args)) <= set(DATASETS)


def train_command(script: list, dataset: str, seed: int, iterations: int, eval_divisor: int,
                  eval_episodes: int, out: str, extra: str = "", checkpoint: str | None = None,
                  world: list | None = None, mlp_input: str = "relative") -> list:
    """The command line of one training job: `script` (and the checkpoint it refines) on
    `dataset` for `iterations`, evaluating every iterations // eval_divisor with `eval_episodes`
    per layout, writing `out` (replacing what a failed attempt left), then `extra`."""
    return [sys.executable, *script, *([checkpoint] if checkpoint else []), *(world or []),
            "--dataset", dataset, "--seed", str(seed), "--iterations", str(iterations),
            "--eval-every", str(max(1, iterations // eval_divisor)),
            "--eval-episodes", str(eval_episodes), "--mlp-input", mlp_input,
            "--out", out, "--overwrite", *shlex.split(extra)]


def build_jobs(args: Args) -> list[Job]:
    """The job graph: datasets, then seed by seed and dataset by dataset the HHIM init (2500
    iterations), the stage 1 w init run of --refine-from when it is one of its own, and every
    chosen row; a row runs its --budgets, else (paper and ladder presets) its CHOSEN_BUDGETS,
    else the preset's iterations of its kind."""
    _, _, eval_divisor, eval_episodes = PRESETS[args.preset]
    seeds = report_seeds(args)
    runs = os.path.join(args.results, "runs")
    paths = dataset_paths(args)
    world = [] if args.world == worlds.DEFAULT_WORLD else ["--world", args.world]
    jobs = [Job(f"data-{dataset}", [sys.executable, "collect_data.py", *world, *LADDER[dataset],
                                    "--out", path], path)
            for dataset, path in paths.items()]
    stage1_init, refined = ROWS["Stage 1, w init"], refined_run(args)
    wanted = set(chosen_runs(args))
    if wanted & {"horible_vrn", "hbcq"}:
        wanted.add(refined)
    if wanted & {"stage1_init", refined}:
        wanted.add("hhim_init")
    for seed in range(seeds):
        for dataset, path in paths.items():
            def train(name, script, kind, needs=None, n=None):
                out = os.path.join(runs, f"{name}-{dataset}-s{seed}")
                if needs == "stage1_init":
                    needs = refined
                checkpoint = (os.path.join(runs, f"{needs}-{dataset}-s{seed}", "checkpoint.pt")
                              if needs else None)
                n = n or iterations_of(args, name, kind)
                command = train_command(script, path, seed, n, eval_divisor, eval_episodes, out,
                                        args.extra, checkpoint, world, args.mlp_input)
                jobs.append(Job(f"{name}-{dataset}-s{seed}", command,
                                os.path.join(out, "results.json"),
                                [f"data-{dataset}"] + ([f"{needs}-{dataset}-s{seed}"] if needs else [])))
            if "hhim_init" in wanted:
                train("hhim_init", ["hhim.py"], "init")
            if refined != "stage1_init" and refined in wanted:
                train(refined, *stage1_init[1:], n=args.refine_from)
            for row in table_rows(args.world):
                if ROWS[row][0] in wanted:
                    train(*ROWS[row])
    return jobs


RESULTS_KEYS = ("curve", "wall_time_s", *PROTOCOLS)  # what a table reads of a run's results.json


def load_results(path: str) -> tuple[dict | None, str | None]:
    """A run's results.json and None, or None and why it cannot be tabulated: it does not
    parse (a cut copy, a full disk), or lacks a figure that the table reads."""
    try:
        with open(path) as f:
            results = json.load(f)
    except (OSError, ValueError) as error:  # JSONDecodeError and UnicodeDecodeError included
        return None, f"does not parse ({type(error).__name__}: {error})"
    if not isinstance(results, dict):
        return None, "is not a JSON object"
    missing = [key for key in RESULTS_KEYS if key not in results]
    if missing:
        return None, f"lacks {', '.join(missing)}"
    try:
        float(results["wall_time_s"])
        points = [results[protocol][kind] for protocol in PROTOCOLS for kind in ("best", "last")]
        points += [point[protocol] for point in results["curve"] for protocol in PROTOCOLS]
        if not results["curve"] or any(not isinstance(point["iteration"], int)
                                       for point in results["curve"]):
            return None, "has no learning curve"
        for point in points:
            for setting in SETTINGS:
                float(point[setting])
    except (KeyError, TypeError, ValueError) as error:
        return None, f"lacks a figure ({type(error).__name__}: {error})"
    return results, None


def set_damaged_aside(jobs: list[Job]) -> None:
    """Move every finished job's results.json that load_results refuses to results.json.damaged,
    one line each, so that the job is not done and runs again."""
    for job in jobs:
        if job.done_file.endswith("results.json") and os.path.exists(job.done_file):
            problem = load_results(job.done_file)[1]
            if problem:
                os.replace(job.done_file, f"{job.done_file}.damaged")
                print(f"damaged: {job.done_file} {problem}; moved to results.json.damaged, "
                      f"{job.name} runs again", flush=True)


def rerun_for_missing_checkpoints(jobs: list[Job]) -> None:
    """Mark to run again every finished training job whose checkpoint.pt a job that is not done
    needs and its folder lacks (Table 1's runs keep results.json, not checkpoint.pt), one line
    each; a job marked so is not done, so the same holds for the checkpoints it needs."""
    by_name = {job.name: job for job in jobs}
    for job in reversed(jobs):  # a job comes after the jobs it needs
        if os.path.exists(job.done_file) and not job.rerun:
            continue
        for need in (by_name[name] for name in job.needs):
            checkpoint = os.path.join(os.path.dirname(need.done_file), "checkpoint.pt")
            if (need.done_file.endswith("results.json") and os.path.exists(need.done_file)
                    and not need.rerun and not os.path.exists(checkpoint)):
                need.rerun = True
                print(f"{need.name} is finished but has no {checkpoint}, which {job.name} "
                      f"needs: it runs again", flush=True)


def run_results(runs_dir: str) -> list[tuple[str, dict | None, str | None]]:
    """(path, results, problem) of every run folder's results.json in `runs_dir` (load_results)."""
    paths = [os.path.join(runs_dir, folder, "results.json")
             for folder in (sorted(os.listdir(runs_dir)) if os.path.isdir(runs_dir) else [])]
    return [(path, *load_results(path)) for path in paths if os.path.exists(path)]


def read_meta(path: str) -> dict:
    """The `meta` JSON of the dataset at `path` ({} when it has none), its arrays unread (a full
    load_dataset is slow); np.load's and json's errors pass through."""
    with np.load(path) as data:
        return json.loads(str(data["meta"])) if "meta" in data else {}


def dataset_success(path: str) -> float | None:
    """The success rate of the episodes of the dataset at `path` (its meta's "success_rate",
    which collect_data.py records); None when it is missing, unreadable or records none."""
    try:
        return read_meta(path).get("success_rate")
    except Exception:  # missing (FileNotFoundError) or damaged: np.load raises many kinds
        return None


def not_reusable(job: Job, mlp_input: str = "relative",
                 world: worlds.World = worlds.POINTMAZENAV) -> str | None:
    """Why a finished job's file must not be reused (None: it may): the dataset's `meta` names
    another world or records other physics than the world's now (only `meta` is read: a full
    load_dataset is slow), the run's checkpoint.pt does not load (checkpoints.load_checkpoint:
    another world, other physics, unreadable), the run was trained with another --mlp-input, or
    for another number of iterations than the job's."""
    if job.done_file.endswith(".npz"):
        try:
            meta = read_meta(job.done_file)
        except Exception as error:  # np.load raises many kinds for a damaged file
            return f"{job.done_file}: not a readable dataset ({type(error).__name__}: {error})"
        recorded = meta.get("world", worlds.DEFAULT_WORLD)
        if recorded != world.name:
            return f"{job.done_file}: a dataset of the world {recorded}, this table is in {world.name}"
        mismatch = common.physics_mismatch(meta.get("physics"), world.physics())
        return f"{job.done_file}: {mismatch}" if mismatch else None
    path = os.path.join(os.path.dirname(job.done_file), "checkpoint.pt")
    try:
        if os.path.exists(path):
            form = checkpoints.load_checkpoint(path, world=world)["args"].get("mlp_input",
                                                                              "relative")
            if form != mlp_input:
                return f"{path}: trained with --mlp-input {form}, this table has {mlp_input}"
    except ValueError as error:
        return str(error)
    results = load_results(job.done_file)[0]
    if results and "--iterations" in job.command:
        ran, wanted = results["curve"][-1]["iteration"], int(
            job.command[job.command.index("--iterations") + 1])
        if ran != wanted:
            return f"{job.done_file}: a run of {ran} iterations, this job has {wanted}"
    return None


def run_job(job: Job) -> tuple[str, int, float]:
    """Run one job as a subprocess (torch on one thread); its output goes to a log beside it."""
    start = time.time()
    folder = os.path.dirname(job.done_file) or "."
    os.makedirs(folder, exist_ok=True)
    log_path = os.path.join(folder, f"{job.name}.log")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with open(log_path, "w") as log:
        code = subprocess.call(job.command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)
    return job.name, code, time.time() - start


def execute(jobs: list[Job], submit, poll_seconds: float = 0.5, slots: int | None = None) -> dict:
    """Run the job graph: submit the jobs whose needs are done, in the order of `jobs`, at most
    `slots` at a time (None: all at once), so that with local workers a seed's chain (HHIM init,
    stage 1 w init, stage 2, HBCQ) finishes before the next seed starts; a failed job's dependants
    are skipped. `submit(job)` returns a future. Returns {name: "done" | "failed" | "skipped"}."""
    status = {job.name: "done" for job in jobs if os.path.exists(job.done_file) and not job.rerun}
    pending = [job for job in jobs if job.name not in status]
    running: dict = {}
    print(f"{len(jobs)} jobs, {len(status)} already done, {len(pending)} to run", flush=True)
    while pending or running:
        for job in list(pending):
            if any(status.get(need) in ("failed", "skipped") for need in job.needs):
                status[job.name] = "skipped"
                pending.remove(job)
                print(f"skipped {job.name} (a job it needs failed)", flush=True)
            elif (all(status.get(need) == "done" for need in job.needs)
                  and (slots is None or len(running) < slots)):
                running[job.name] = (job, submit(job))
                pending.remove(job)
        for name, (job, future) in list(running.items()):
            if future.done():
                del running[name]
                try:
                    _, code, seconds = future.result()
                except Exception as error:  # a worker lost or the job could not start
                    code, seconds = f"{type(error).__name__}: {error}", 0.0
                ok = code == 0 and os.path.exists(job.done_file)
                status[name] = "done" if ok else "failed"
                print(f"{'finished' if ok else 'FAILED'} {name} in {seconds:.0f} s"
                      + ("" if ok else f" (exit {code}; log in its run folder)"), flush=True)
        time.sleep(poll_seconds)
    return status


def mean_se(values) -> tuple[float, float]:
    """Mean and standard error (sample std / sqrt(n); 0 for one value)."""
    values = np.asarray(values, dtype=float)
    se = values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else 0.0
    return float(values.mean()), float(se)


def cell(mean: float, se: float, seeds: int, signed: bool = False) -> str:
    """A mean over seeds as a table cell: the mean +- its standard error, the mean alone for one
    seed (one value has no standard error)."""
    value = f"{mean:+.3f}" if signed else f"{mean:.3f}"
    return value if seeds < 2 else f"{value} +- {se:.3f}"


def aggregate(runs_dir: str, protocol: str = PROTOCOLS[0], names: dict | None = None,
              datasets: tuple = DATASETS, seeds: int | None = None) -> dict:
    """{(row, dataset): {"best"|"last": {setting: (mean, se)}, "seeds": n, "wall_time_s": the
    runs' sum, "by_seed": {seed: that run's figures}, "curves": [...]}}
    under evaluation `protocol`, for each of `datasets`; a curve is [{"iteration": i, setting:
    success}, ...]. `names` {row: run name}: the rows (default: ROWS); `seeds`: only the runs of
    seeds 0 to seeds - 1 (default: every seed). A run whose results.json load_results refuses is
    left out (write_report names it)."""
    table = {}
    finished = {os.path.basename(os.path.dirname(path)): results
                for path, results, _ in run_results(runs_dir) if results is not None}
    for row, name in (names or {row: name for row, (name, *_rest) in ROWS.items()}).items():
        for dataset in datasets:
            prefix = f"{name}-{dataset}-s"
            by_seed = {seed: results for folder, results in finished.items()
                       if folder.startswith(prefix) and (seed := folder[len(prefix):]).isdigit()
                       and (seeds is None or int(seed) < seeds)}
            if by_seed:
                results = list(by_seed.values())
                table[row, dataset] = {
                    kind: {s: mean_se([r[protocol][kind][s] for r in results]) for s in SETTINGS}
                    for kind in ("best", "last")} | {
                    "seeds": len(results), "wall_time_s": sum(r["wall_time_s"] for r in results),
                    "by_seed": {seed: r[protocol] for seed, r in by_seed.items()},
                    "curves": [[{"iteration": p["iteration"], **p[protocol]} for p in r["curve"]]
                               for r in results],
                    "option_recovery": [(r["option_accuracy"],
                                         r["option_accuracy_best_permutation"],
                                         r["best_permutation"])
                                        for r in results if "option_accuracy" in r]}
    return table


def compare(table, a, b, dataset, setting, policies: tuple = ("best",)) -> str:
    """Is row a better than row b? The difference of their means under each of `policies` ("best",
    "last") with its standard error, each named when there are several."""
    if (a, dataset) not in table or (b, dataset) not in table:
        return f"{a} vs {b} ({dataset}, {setting}): missing runs"
    one_seed = min(table[a, dataset]["seeds"], table[b, dataset]["seeds"]) < 2
    differences = []
    for policy in policies:
        (ma, sa), (mb, sb) = (table[row, dataset][policy][setting] for row in (a, b))
        diff, se = ma - mb, float(np.hypot(sa, sb))
        text = (f"{diff:+.3f}, one seed only: no standard error, no verdict" if one_seed
                else significance(diff, se))
        differences.append(text if len(policies) == 1 else f"{policy} {text}")
    return f"{a} - {b} ({dataset}, {setting[-1]}): {'; '.join(differences)}"


def significance(diff: float, se: float) -> str:
    """A difference with its standard error and verdict: 'holds' = more than 2 SE above 0."""
    if se == 0 and diff != 0:  # every seed scored alike: 2 SE would call any difference real
        return f"{diff:+.3f} +- 0.000, no spread over seeds: no verdict"
    verdict = "holds" if diff > 2 * se else "reversed" if diff < -2 * se else "not significant"
    return f"{diff:+.3f} +- {se:.3f}: {verdict}"


def verdicts(table, rows=tuple(ROWS), policies: tuple = ("best",)) -> list[str]:
    """H.1-3 (Sect. 1, 5.4) as comparisons of the `policies`' means; 'holds' = difference > 2 SE;
    only the comparisons between `rows` (the rows of the table's world)."""
    lines = ["H.1 (BC VRN generalises better than BC):"]
    lines += [compare(table, "BC VRN", "BC", d, s, policies)
              for d in DATASETS for s in SETTINGS[1:]]
    lines += ["H.2 (stage 1 w init beats HHIM and BC VRN on settings 2, 3):"]
    lines += [compare(table, "Stage 1, w init", b, d, s, policies)
              for b in ("HHIM", "BC VRN") for d in DATASETS for s in SETTINGS[1:]]
    lines += ["H.3 (stage 2 improves on stage 1 w init on mediocre data; HBCQ is worse):"
              if "HBCQ" in rows else "H.3 (stage 2 improves on stage 1 w init on mediocre data):"]
    lines += [compare(table, "HORIBLe-VRN", b, "mediocre", s, policies)
              for b in ("Stage 1, w init", "HBCQ") if b in rows for s in SETTINGS]
    return lines


BUDGET_CANDIDATES, BUDGET_RISE = (10000, 20000, 40000), 0.02  # budget_rule


def budget_rises(curves: list, setting: str = "setting_1",
                 candidates: tuple = BUDGET_CANDIDATES) -> dict | None:
    """{N: (mean, standard error)} of the rise of the success from each of `candidates` to the
    last one (the difference seed by seed) over the seeds' learning curves ([{"iteration": i,
    setting: success}, ...] each); None while a curve lacks a candidate."""
    at = [{point["iteration"]: point[setting] for point in curve} for curve in curves]
    if not at or any(n not in seed for seed in at for n in candidates):
        return None
    return {n: mean_se([seed[candidates[-1]] - seed[n] for seed in at]) for n in candidates}


def budget_rule(curves: list, setting: str = "setting_1", candidates: tuple = BUDGET_CANDIDATES,
                rise: float = BUDGET_RISE) -> int | None:
    """A row's budget from its seeds' learning curves: the smallest N of `candidates` after which
    the mean success rises by less than `rise`, or by less than 2 standard errors, up to the last
    candidate (budget_rises). None while a curve lacks a candidate."""
    rises = budget_rises(curves, setting, candidates)
    for n, (mean, se) in (rises or {}).items():
        if mean < rise or mean < 2 * se:
            return n
    return None


def budget_section(table, protocol: str = PROTOCOLS[0]) -> list[str]:
    """The budget table of the rows whose curves reach every candidate: N by budget_rule on
    setting 1, and the curve's last two points (mean +- standard error over seeds)."""
    lines = []
    for (row, dataset), entry in table.items():
        n = budget_rule(entry["curves"])
        if n is not None:
            last_two = sorted({p["iteration"] for p in entry["curves"][0]})[-2:]
            points = [mean_se([p["setting_1"] for curve in entry["curves"] for p in curve
                               if p["iteration"] == i]) for i in last_two]
            rises = [budget_rises(entry["curves"])[c] for c in BUDGET_CANDIDATES[:-1]]
            seeds = len(entry["curves"])
            lines.append(f"| {row} | {dataset} | {seeds} | {n} | " + " | ".join(
                f"{i}: {cell(m, se, seeds)}" for i, (m, se) in zip(last_two, points)) + " | "
                + " / ".join(cell(m, se, seeds, signed=True) for m, se in rises) + " |\n")
    if not lines:
        return []
    return [f"\n## Budgets ({protocol}, setting 1)\n\nEach row's budget N: the smallest of "
            f"{', '.join(map(str, BUDGET_CANDIDATES))} after which the mean setting-1 success "
            f"rises by less than {BUDGET_RISE}, or by less than 2 standard errors, up to "
            f"{BUDGET_CANDIDATES[-1]} (`budget_rule`); the curve's last two points; the rise to "
            f"{BUDGET_CANDIDATES[-1]} from each smaller candidate (per-seed differences).\n\n"
            f"| row | dataset | seeds | N | second to last | last | rise to "
            f"{BUDGET_CANDIDATES[-1]} from {' / '.join(map(str, BUDGET_CANDIDATES[:-1]))} |\n"
            f"|---|---|---|---|---|---|---|\n",
            *lines]


FAR = 0.15  # a row this far from the paper in most of its columns gets a row ablation


def fidelity(table, paper, policy: str = "best") -> dict:
    """How close the `policy` ("best", "last") means are to the paper's Table 1: the cells within 0.10 of
    the paper's value, the mean absolute deviation, and the fraction of row orderings as in the
    paper (in every column, the pairs of rows whose paper values differ by more than 0.05; a tie
    of ours counts as a different ordering); per row, ours minus the paper's in each column
    (None where the row has no runs), and the rows more than FAR from the paper in most of the
    columns they have."""
    same_order = []
    signed = {row: [None] * (len(DATASETS) * len(SETTINGS)) for row in ROWS if row in paper}
    for d, dataset in enumerate(DATASETS):
        for s, setting in enumerate(SETTINGS):
            column = {row: (table[row, dataset][policy][setting][0], paper[row][3 * d + s][0])
                      for row in signed if (row, dataset) in table}
            for row, (ours, theirs) in column.items():
                signed[row][3 * d + s] = ours - theirs
            for (ours_a, paper_a), (ours_b, paper_b) in itertools.combinations(column.values(), 2):
                if abs(paper_a - paper_b) > 0.05:
                    same_order.append((ours_a - ours_b) * (paper_a - paper_b) > 0)
    deviations = [abs(v) for values in signed.values() for v in values if v is not None]
    far = [row for row, values in signed.items()
           if 2 * sum(v is not None and abs(v) > FAR for v in values)
           > sum(v is not None for v in values)]
    return {"cells": len(deviations),
            "within_0.10": int(sum(deviation <= 0.10 + 1e-12 for deviation in deviations)),
            "mean_absolute_deviation": float(np.mean(deviations)) if deviations else float("nan"),
            "pairs": len(same_order),
            "orderings": float(np.mean(same_order)) if same_order else float("nan"),
            "signed": signed, "far_rows": far}


def protocol_section(table, paper, protocol: str, rows: tuple = tuple(ROWS)) -> list[str]:
    """The Table 1 of one evaluation protocol: best and last policies of `rows`, fidelity and
    verdicts of both; with `paper` None (another world), no paper values and no fidelity."""
    header = ("| row | " + " | ".join(f"{d} {s[-1]}" for d in DATASETS for s in SETTINGS) + " |\n"
              + "|---" * 7 + "|\n")
    headline = " (the headline)" if protocol == PROTOCOLS[0] else ""
    text = [f"\n## Protocol \"{protocol}\"{headline}\n"]
    for kind in ("best", "last"):
        text.append(f"\n### {kind.capitalize()} policies ({protocol})\n\n{header}")
        for row in rows:
            cells = []
            for d, dataset in enumerate(DATASETS):
                for s, setting in enumerate(SETTINGS):
                    ours = table.get((row, dataset))
                    mine = cell(*ours[kind][setting], ours["seeds"]) if ours else "-"
                    if kind == "best" and paper and row in paper:
                        pm, ps = paper[row][3 * d + s]
                        mine += f" [{pm:.3f} +- {ps:.3f}]"
                    cells.append(mine)
            text.append(f"| {row} | " + " | ".join(cells) + " |\n")
        beyond = [row for row in rows if paper and row not in paper]
        if kind == "best" and beyond:
            text.append(f"\nBeyond the paper (no paper value, not in the fidelity figures): "
                        f"{', '.join(beyond)}.\n")
    if paper:
        figures, last = fidelity(table, paper), fidelity(table, paper, "last")
        text.append(f"\n### Fidelity to the paper ({protocol}, best policies' means)\n\n"
                    f"- cells within 0.10 of the paper's value: {figures['within_0.10']}/"
                    f"{figures['cells']}\n"
                    f"- mean absolute deviation from the paper: "
                    f"{figures['mean_absolute_deviation']:.3f}\n"
                    f"- row orderings as in the paper: {figures['orderings']:.2f} (of "
                    f"{figures['pairs']} pairs of rows whose paper values differ by more than "
                    f"0.05, within a column)\n"
                    f"- rows more than {FAR} from the paper in most of their columns: "
                    f"{', '.join(figures['far_rows']) or 'none'}\n"
                    f"- the same figures for the last policies' means: {last['within_0.10']}/"
                    f"{last['cells']} cells, deviation {last['mean_absolute_deviation']:.3f}, "
                    f"orderings {last['orderings']:.2f}; rows far: "
                    f"{', '.join(last['far_rows']) or 'none'}\n\n"
                    f"Ours minus the paper's, settings 1 / 2 / 3:\n\n"
                    f"| row | optimal | mediocre |\n|---|---|---|\n")
        for row in (row for row in rows if row in figures["signed"]):
            values = [f"{v:+.2f}" if v is not None else "-" for v in figures["signed"][row]]
            text.append(f"| {row} | {' / '.join(values[:3])} | {' / '.join(values[3:])} |\n")
    text.append(f"\n### Hypotheses ({protocol}, best and last policies; 'holds' = difference "
                f"> 2 standard errors)\n\n")
    text += [f"- {line}\n" if not line.startswith("H.") else f"\n{line}\n\n"
             for line in verdicts(table, rows, ("best", "last"))]
    return text


def refinement_section(table, protocol: str = PROTOCOLS[0],
                       datasets: tuple = DATASETS) -> list[str]:
    """Stage 2 against the stage 1 w init run whose final checkpoint it refines (Alg. 2, l.
    12-20), paired by seed, on each of `datasets`: HORIBLe-VRN's last and best policies minus that
    run's last policy, that run's best minus its last (what choosing the best of its evaluations
    adds), and the two best policies (H.3's comparison, paired); mean +- standard error of the
    per-seed differences."""
    differences = (  # (label, (run, policy) minus (run, policy)); run 0 refines run 1
        ("HORIBLe-VRN last - stage 1 w init last (its start)", (0, "last"), (1, "last")),
        ("HORIBLe-VRN best - stage 1 w init last", (0, "best"), (1, "last")),
        ("stage 1 w init best - stage 1 w init last", (1, "best"), (1, "last")),
        ("HORIBLe-VRN best - stage 1 w init best", (0, "best"), (1, "best")))
    lines = []
    for dataset in datasets:
        refined, start = (table.get((row, dataset), {}).get("by_seed", {})
                          for row in ("HORIBLe-VRN", "Stage 1, w init"))
        pairs = [(refined[seed], start[seed]) for seed in sorted(refined) if seed in start]
        if len(pairs) < 2:
            continue
        for label, (a, a_kind), (b, b_kind) in differences:
            cells = [significance(*mean_se([pair[a][a_kind][s] - pair[b][b_kind][s]
                                            for pair in pairs])) for s in SETTINGS]
            lines.append(f"| {dataset} | {label} | {len(pairs)} | {' | '.join(cells)} |\n")
    if not lines:
        return []
    return [f"\n### Stage 2 against the policy it refines ({protocol}, paired by seed)\n\n"
            "Each HORIBLe-VRN run refines the final checkpoint (the last policy) of the stage 1 "
            "w init run of its seed: differences per seed, mean +- standard error over seeds "
            "('holds' = more than 2 standard errors above 0).\n\n"
            "| dataset | difference | seeds | setting 1 | setting 2 | setting 3 |\n"
            "|---|---|---|---|---|---|\n", *lines]


def option_recovery_section(table, rows: tuple = tuple(ROWS)) -> list[str]:
    """Stage 1's option recovery per row and dataset, over the seeds whose runs measured it:
    the agreement of the final posterior's argmax (Eq. 4) with the collector's HL actions, as
    labelled and under the best relabelling, and the seeds whose best relabelling changes no
    label."""
    lines = []
    for row in rows:
        for dataset in DATASETS:
            runs = table.get((row, dataset), {}).get("option_recovery")
            if runs:
                (labelled, labelled_se), (relabelled, relabelled_se) = (
                    mean_se([run[k] for run in runs]) for k in (0, 1))
                identity = sum(list(run[2]) == sorted(run[2]) for run in runs)
                lines.append(f"| {row} | {dataset} | {cell(labelled, labelled_se, len(runs))} | "
                             f"{cell(relabelled, relabelled_se, len(runs))} | "
                             f"{identity}/{len(runs)} |\n")
    if not lines:
        return []
    return ["\n## Stage 1's option recovery\n\nThe final iteration's posterior argmax (Eq. 4) "
            "against the collector's HL actions on a fixed subset of the segments, mean +- "
            "standard error over seeds; under the best permutation of the inferred options' "
            "labels; the seeds whose best permutation is the identity (options in the "
            "collector's order North, East, South, West).\n\n"
            "| row | dataset | option recovery | best permutation | identity |\n"
            "|---|---|---|---|---|\n", *lines]


def iterations_line(table: dict, rows: tuple) -> str:
    """Each row's iterations from its runs' last evaluations (several counts joined by /), in
    the order of `rows`, from `table` ({(row, dataset): aggregate's entry})."""
    parts = []
    for row in rows:
        counts = sorted({curve[-1]["iteration"] for (name, _), entry in table.items()
                         if name == row for curve in entry["curves"]})
        if counts:
            parts.append(f"{row} {'/'.join(map(str, counts))}")
    return f"Iterations per row (its runs' last evaluation): {', '.join(parts)}."


def write_report(args: Args, seconds: float) -> str:
    """The report of the finished runs in RESULTS/runs, written there: table1.md and its plots,
    or ladder.md and ladder.png (is_ladder_report); returns the markdown."""
    runs = os.path.join(args.results, "runs")
    finished = run_results(runs)
    for path, _, problem in finished:
        if problem:
            print(f"damaged: {path} {problem}; left out of the table", file=sys.stderr)
    ladder = is_ladder_report(args)
    datasets = chosen_datasets(args) if ladder else DATASETS  # a table shows both, whichever ran
    seed_count = report_seeds(args)
    names = ({row: ROWS[row][0] for row in table_rows(args.world)  # the ladder's rows alone
              if ROWS[row][0] in chosen_runs(args)} if ladder else None)
    tables = {protocol: aggregate(runs, protocol, names, datasets, seed_count)
              for protocol in PROTOCOLS}
    table = tables[PROTOCOLS[0]]
    refined = refined_run(args)
    refined_tables = {protocol: {} if refined == "stage1_init" else aggregate(
        runs, protocol, {"Stage 1, w init": refined}, datasets, seed_count)
        for protocol in PROTOCOLS}
    starts = {protocol: {**tables[protocol], **refined_tables[protocol]}  # what stage 2 refines
              for protocol in PROTOCOLS}
    inits = aggregate(runs, PROTOCOLS[0], {"HHIM init": "hhim_init"}, datasets, seed_count)
    own_world = args.world == worlds.DEFAULT_WORLD
    seeds = sorted({v["seeds"] for v in table.values()}) or [0]
    world = "" if own_world else f" --world {args.world}"
    command = (f"`python reproduce.py{world}" + (f" --preset {args.preset}" if args.preset else "")
               + (f" --seeds {args.seeds}" if args.seeds else "")
               + (f" --datasets {' '.join(args.datasets)}" if args.datasets and ladder else "")
               + (f" --rows {' '.join(args.rows)}" if args.rows else "")
               + (" --budgets " + " ".join(f"{name} {n}" for name, n in args.budgets.items())
                  if args.budgets else "")
               + (f" --refine-from {args.refine_from}" if args.refine_from else "")
               + (f" --mlp-input {args.mlp_input}" if args.mlp_input != "relative" else "") + "`"
               + (" (the tables rebuilt from its finished runs by --table-only)"
                  if args.table_only else ""))
    run_minutes = sum(entry["wall_time_s"] for runs_shown in (table, refined_tables[PROTOCOLS[0]],
                                                              inits)
                      for entry in runs_shown.values()) / 60
    invocation = "" if args.table_only else (f"this invocation: {seconds / 60:.1f} min on "
                                             f"{os.cpu_count()} CPU cores, no GPU used; ")
    summary = (f"Command: {command}; {'/'.join(map(str, seeds))} "
               f"seed{'s' if seeds != [1] else ''} per row; MLP input: {args.mlp_input}; "
               f"{invocation}sum of its runs' wall times (the HHIM initialisations included) "
               f"{run_minutes:.1f} min. "
               + iterations_line({**table, **inits}, (*table_rows(args.world), "HHIM init")))
    best_policy = ("A run's best policy is its evaluation with the highest setting-1 success (ties "
                   "to the later one), with all three settings of that one evaluation")
    protocols = ("Two evaluation protocols, each with its own best policy: \"sampled\" (the "
                 "headline), the Gaussian policies' actions sampled from the learned Gaussian; "
                 "\"mean\", their means. The HL acts by its argmax and TD3+BC's actor is "
                 "deterministic under both.")
    if ladder:
        return write_ladder(args, tables, starts, f"{summary} Cells: mean +- standard error over "
                            f"seeds of the best policies' success rates in settings 1 and 3; "
                            f"data: the dataset's own success rate (the share of its episodes "
                            f"that reach the goal; - where its .npz is missing). {best_policy}. "
                            f"{protocols}")
    paper = json.load(open(os.path.join(ROOT, "paper_table1.json")))["rows"] if own_world else None
    title = ("Table 1, reproduced" if own_world else
             f"Table 1's rows in {args.world} (no paper values: the paper has no such world; "
             f"settings 1 and 2: two halves of the maze's start/goal cell pairs, setting 3: the "
             f"other PointMaze mazes)")
    if args.preset == "curves":
        title += (" from the learning curves (not Table 1 of record: a best policy here is the "
                  "best of more evaluations, which inflates it)")
    paper_cells = "; [the paper's value]" if own_world else ""
    earlier = sum("settings_revision" not in results for _, results, _ in finished if results)
    if own_world and earlier:
        paper_cells += (f". {earlier} of the runs predate setting 2 as the paper defines it "
                        f"(setting 1's pairs and their swaps): their setting-2 figures are of the "
                        f"earlier setting 2, every pair of setting 1's start and goal tiles but "
                        f"setting 1's own (benchmarks/setting2.py re-evaluates their best "
                        f"policies)")
    text = [f"# {title}\n\n{summary} Cells: "
            f"mean +- standard error over seeds of the success rate (12 layouts x "
            f"--eval-episodes per setting and seed: 120 for the paper preset, 60 for quick)"
            f"{paper_cells}. {best_policy}; its last policy is its final evaluation. "
            f"{protocols}\n"]
    for protocol in PROTOCOLS:
        text += protocol_section(tables[protocol], paper, protocol, table_rows(args.world))
        text += refinement_section(starts[protocol], protocol)
    if args.preset == "curves":  # the rule reads the curve runs, not Table 1's four evaluations
        text += budget_section(table)
    text += option_recovery_section(table, table_rows(args.world))
    others = ", ".join(f"`table1_{p}.png`, `curves_{p}.png` ({p})" for p in PROTOCOLS[1:])
    text.append(f"\nPlots: `table1.png` and `curves.png` ({PROTOCOLS[0]}: best policies, success "
                f"vs iteration), {others}.\n")
    report = "".join(text)
    with open(os.path.join(args.results, "table1.md"), "w") as f:
        f.write(report)
    for protocol in PROTOCOLS:
        suffix = "" if protocol == PROTOCOLS[0] else f"_{protocol}"
        plot(tables[protocol], paper, args.results, suffix, protocol, table_rows(args.world))
    return report


LADDER_SETTINGS = ("setting_1", "setting_3")  # the settings of ladder.md and ladder.png


def ladder_section(table, protocol: str, rows: tuple, success: dict) -> list[str]:
    """One protocol's ladder table: a line per dataset of `success` {dataset: its own success
    rate or None}, with that rate and the best policies of `rows` in LADDER_SETTINGS."""
    header = ("| dataset | data | "
              + " | ".join(f"{row} {s[-1]}" for row in rows for s in LADDER_SETTINGS) + " |\n"
              + "|---" * (2 + len(rows) * len(LADDER_SETTINGS)) + "|\n")
    headline = " (the headline)" if protocol == PROTOCOLS[0] else ""
    text = [f"\n## Protocol \"{protocol}\"{headline}: best policies\n\n{header}"]
    for dataset, rate in success.items():
        cells = ["-" if rate is None else f"{rate:.3f}"]
        for row in rows:
            entry = table.get((row, dataset))
            cells += [cell(*entry["best"][s], entry["seeds"]) if entry else "-"
                      for s in LADDER_SETTINGS]
        text.append(f"| {dataset} | {' | '.join(cells)} |\n")
    return text


def write_ladder(args: Args, tables: dict, starts: dict, header: str) -> str:
    """ladder.md (`header`, then per protocol of `tables` {protocol: aggregate} the ladder table
    and stage 2 paired with the runs of `starts` that it refines) and ladder.png, in RESULTS, on
    chosen_datasets with the rows of chosen_runs; returns ladder.md's text."""
    chosen = chosen_runs(args)
    rows = tuple(row for row in table_rows(args.world) if ROWS[row][0] in chosen)
    success = {dataset: dataset_success(path) for dataset, path in dataset_paths(args).items()}
    text = [f"# The data-quality ladder\n\n{header} Datasets (reproduce.LADDER): the optimal "
            f"collector with --hl-epsilon E (optimal-hlE) or --ll-noise S (optimal-llS), and the "
            f"mediocre collector.\n"]
    for protocol in PROTOCOLS:
        text += ladder_section(tables[protocol], protocol, rows, success)
        text += refinement_section(starts[protocol], protocol, tuple(success))
    text.append(f"\nPlot: `ladder.png` ({PROTOCOLS[0]}: the best policies against the datasets' "
                f"own success rates).\n")
    report = "".join(text)
    with open(os.path.join(args.results, "ladder.md"), "w") as f:
        f.write(report)
    plot_ladder(tables[PROTOCOLS[0]], rows, success, args.results)
    return report


def plot_ladder(table, rows: tuple, success: dict, results_dir: str) -> None:
    """ladder.png: a panel per setting of LADDER_SETTINGS, each row's best policies (mean +- one
    standard error over seeds) against the datasets' own success rates `success` {dataset: rate
    or None}: a line through the datasets not in LADDER_MARKERS (the HL-noise ladder), and those
    of LADDER_MARKERS apart with their markers; a dataset without a rate is left out."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    fig, axes = plt.subplots(1, len(LADDER_SETTINGS), figsize=(12, 5), sharey=True)
    for ax, setting in zip(axes, LADDER_SETTINGS):
        for r, row in enumerate(rows):
            points = {dataset: (rate, *table[row, dataset]["best"][setting])
                      for dataset, rate in success.items()
                      if rate is not None and (row, dataset) in table}
            joined = [point for dataset, point in points.items() if dataset not in LADDER_MARKERS]
            if joined:
                x, y, se = zip(*joined)
                ax.errorbar(x, y, yerr=se, fmt="o-", color=f"C{r}", capsize=3)
            for dataset, marker in LADDER_MARKERS.items():
                if dataset in points:
                    x, y, se = points[dataset]
                    ax.errorbar([x], [y], yerr=[se], fmt=marker, color=f"C{r}", capsize=3)
        ax.set_title(f"setting {setting[-1]}")
        ax.set_xlabel("the dataset's own success rate")
    axes[0].set_ylabel(f"success rate (best policy, {PROTOCOLS[0]})")
    handles = [Line2D([], [], color=f"C{r}", label=row) for r, row in enumerate(rows)]
    handles.append(Line2D([], [], color="grey", marker="o", label="joined: " + ", ".join(
        dataset for dataset in success if dataset not in LADDER_MARKERS)))
    handles += [Line2D([], [], color="grey", marker=marker, ls="none", label=dataset)
                for dataset, marker in LADDER_MARKERS.items() if dataset in success]
    fig.legend(handles=handles, loc="upper center", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.88))
    fig.savefig(os.path.join(results_dir, "ladder.png"), dpi=100)
    plt.close(fig)


def plot(table, paper, results_dir, suffix: str = "", protocol: str = PROTOCOLS[0],
         rows: tuple = tuple(ROWS)) -> None:
    """table1.png (the best policies of `rows`, beside the paper's where `paper` is given) and
    curves.png (each row's mean over seeds with a band of +- one standard error; on setting 1 a
    dotted line at the budget that budget_rule chooses, where the curves reach its candidates),
    with `suffix` before the extension."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), sharey=True)
    for d, dataset in enumerate(DATASETS):
        for s, setting in enumerate(SETTINGS):
            ax = axes[d, s]
            ours = [table[r, dataset]["best"][setting] if (r, dataset) in table else (np.nan, 0)
                    for r in rows]
            x = np.arange(len(rows))
            ax.bar(x - 0.2, [m for m, _ in ours], 0.4, yerr=[e for _, e in ours], label="this run")
            if paper:
                ax.bar(x + 0.2, [paper[r][3 * d + s][0] if r in paper else np.nan for r in rows],
                       0.4, alpha=0.5, label="paper")
            ax.set_xticks(x, rows, rotation=45, ha="right", fontsize=8)
            ax.set_title(f"{dataset}, setting {s + 1}")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="upper center", ncol=2)
    axes[0, 0].set_ylabel(f"success rate (best policy, {protocol})")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(os.path.join(results_dir, f"table1{suffix}.png"), dpi=100)
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), sharey=True)
    for (row, dataset), entry in table.items():
        d, curves, budget = DATASETS.index(dataset), entry["curves"], budget_rule(entry["curves"])
        steps = [p["iteration"] for p in curves[0]]
        for s, setting in enumerate(SETTINGS):
            values = np.array([[p[setting] for p in c[:len(steps)]] for c in curves])
            mean = values.mean(axis=0)
            se = values.std(axis=0, ddof=1) / np.sqrt(len(values)) if len(values) > 1 else 0 * mean
            color = f"C{list(ROWS).index(row) % 10}"  # a row's colour in every panel
            axes[d, s].plot(steps, mean, marker="o", label=row, color=color)
            axes[d, s].fill_between(steps, mean - se, mean + se, color=color, alpha=0.2)
            if budget is not None and s == 0:  # the budget chosen on setting 1 (budget_rule)
                axes[d, s].axvline(budget, color=color, ls=":", lw=1)
            axes[d, s].set_title(f"{dataset}, setting {s + 1} ({protocol})")
    legend = {label: handle for ax in axes.flat  # every row, whichever panels it has
              for handle, label in zip(*ax.get_legend_handles_labels())}
    axes[0, 0].legend(legend.values(), legend.keys(), fontsize=7)
    axes[1, 1].set_xlabel("iteration")
    fig.tight_layout()
    fig.savefig(os.path.join(results_dir, f"curves{suffix}.png"), dpi=100)
    plt.close("all")


def list_presets() -> None:
    """Without --preset: what each preset runs and costs, then exit status 2."""
    lines = [f"  --preset {name:<6} {seeds} seed{'s' if seeds > 1 else ''}, {iterations['flat']} "
             f"iterations (flat rows) / {iterations['hierarchical']} (hierarchical)"
             + "".join(f", {run} {n}" for run, n in chosen_budgets(name).items())
             + f": {PRESET_TIMES[name]}"
             for name, (seeds, iterations, _, _) in PRESETS.items()]
    print("reproduce.py runs Table 1 (or the data-quality ladder) with a preset; choose one:\n"
          + "\n".join(lines) + "\n  (--table-only rebuilds the tables of finished runs)",
          file=sys.stderr)
    raise SystemExit(2)


def main(args: Args) -> None:
    start = time.time()
    if args.preset is None and not args.table_only:
        list_presets()
    names = [name for name, *_ in ROWS.values()] + ["hhim_init"]
    unknown = [name for name in args.budgets if name not in names]
    if unknown or any(n < 1 for n in args.budgets.values()):
        cli.exit_with_error(f"--budgets {' '.join(f'{k} {v}' for k, v in args.budgets.items())}: "
                            f"a run name of {', '.join(names)} and iterations >= 1 each")
    rows = [ROWS[row][0] for row in table_rows(args.world)]
    if unknown := [name for name in args.rows if name not in rows]:
        cli.exit_with_error(f"--rows {' '.join(unknown)}: not a row of this world; the rows are "
                            f"{', '.join(rows)}")
    if unknown := [name for name in args.datasets if name not in LADDER]:
        cli.exit_with_error(f"--datasets {' '.join(unknown)}: not a dataset of the ladder; the "
                            f"datasets are {', '.join(LADDER)}")
    if args.world != worlds.DEFAULT_WORLD and (args.datasets or args.preset == "ladder"):
        cli.exit_with_error(f"--world {args.world}: the ladder's datasets (--datasets, --preset "
                            f"ladder) are collected in {worlds.DEFAULT_WORLD} only")
    if args.results is None:
        args.results = os.path.join("results",
                                    *([] if args.world == worlds.DEFAULT_WORLD else [args.world]),
                                    *([] if args.preset in (None, "paper", "ladder")
                                      else [args.preset]))
    cli.check_writable(args.results, "--results", folder=True)
    if args.table_only and not aggregate(os.path.join(args.results, "runs"),
                                         datasets=chosen_datasets(args)):
        cli.exit_with_error(f"--table-only: no finished runs (RUN/results.json) in "
                            f"{os.path.join(args.results, 'runs')} to tabulate")
    os.makedirs(args.results, exist_ok=True)
    if not args.table_only:
        cli.check_writable(args.data_dir, "--data-dir", folder=True)
        jobs = build_jobs(args)
        set_damaged_aside(jobs)
        rerun_for_missing_checkpoints(jobs)
        stale = [why for job in jobs
                 if os.path.exists(job.done_file) and not job.rerun
                 and (why := not_reusable(job, args.mlp_input, worlds.get_world(args.world)))]
        if stale:
            cli.exit_with_error(f"{stale[0]} ({len(stale)} finished files so): they cannot be "
                                "reused; give a fresh --results (and --data-dir)")
        if args.dask:
            from dask.distributed import Client, LocalCluster
            cluster = (LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=False,
                                    dashboard_address=None)
                       if args.dask == "local" else None)
            with Client(cluster or args.dask) as client:
                status = execute(jobs, lambda job: client.submit(run_job, job, pure=False))
        else:
            from concurrent.futures import ThreadPoolExecutor  # each job is its own process
            with ThreadPoolExecutor(args.workers) as pool:
                status = execute(jobs, lambda job: pool.submit(run_job, job), slots=args.workers)
        failed = [name for name, s in status.items() if s != "done"]
        if failed:
            print(f"{len(failed)} jobs did not finish: {', '.join(failed)}")
    print(write_report(args, time.time() - start))
    if not args.table_only and failed:
        sys.exit(f"error: {len(failed)} of {len(jobs)} jobs did not finish; the table lacks them "
                 "(run the same command again to retry them)")


if __name__ == "__main__":
    main(cli.parse(Args))
