"""The offline-RL rows' levers, each swept with the rest as in Table 1.

- `alpha`: TD3+BC's weight of its Q term (lambda = alpha / mean |Q|) on optimal data. At alpha = 0
  the actor is deterministic BC, the ceiling of a deterministic actor; the gap to BC (a Gaussian
  policy, sampled) splits into that ceiling (BC minus alpha 0) and what the Q term costs or adds
  (alpha 0 minus alpha). Beside each: the critic's mean Q over its last logged batch.
- `tau`: tau_BCQ of Eq. (11) (`--threshold`) for stage 2 (horible_stage2.py) and HBCQ on
  mediocre data, every run from the final checkpoint of one stage 1 w init run per seed (Alg. 2,
  l. 12). Per value: the paired gain over the checkpoint it refines (last and best policies minus
  that run's last policy), and how far the constraint lets Q overrule the imitation model
  (`harness.bcq_constraint`: the share of segment starts whose constrained argmax of Q is not the
  imitation model's, and the sizes of the allowed sets).

Each (value, seed) run is a job of reproduce.py's kind, with its folder under RESULTS/runs/: it
resumes where it stopped, and `RESULTS/levers.md` is rebuilt from the finished runs. Every run
evaluates four times (at N/4, N/2, 3N/4, N) with 10 episodes per layout, as Table 1's runs.

    python benchmarks/levers.py alpha --iterations 40000
    python benchmarks/levers.py tau --iterations 20000
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import cli  # noqa: E402
import reproduce  # noqa: E402
from evaluation import PROTOCOLS  # noqa: E402

DEFAULT_VALUES = {"alpha": [0.0, 0.5, 2.5, 10.0], "tau": [0.3, 0.1, 0.03, 0.0]}
# lever -> (dataset, the scripts it sweeps as (run name, script arguments), the scripts' option)
LEVERS = {"alpha": ("optimal", [("td3_bc", ["td3_bc.py"])], "--alpha"),
          "tau": ("mediocre", [("horible_vrn", ["horible_stage2.py"]), ("hbcq", ["hbcq.py"])],
                  "--threshold")}
SETTING_COLUMNS = ("setting_1", "setting_3")


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"iterations": cli.AT_LEAST_1, "seeds": cli.AT_LEAST_1,
                              "workers": cli.AT_LEAST_1, "eval_episodes": cli.AT_LEAST_1}
    lever: Annotated[Literal["alpha", "tau"], tyro.conf.Positional]
    """alpha: TD3+BC's Q weight on optimal data; tau: tau_BCQ of stage 2 and HBCQ on mediocre"""
    iterations: int = 10000
    """gradient steps of every run (the row's budget)"""
    values: Annotated[list[float] | None, cli.unset("FLOAT [FLOAT ...]")] = None
    """the values swept (default: alpha 0 0.5 2.5 10, tau 0.3 0.1 0.03 0)"""
    seeds: int = 3
    """seeds 0 .. N-1 of every value"""
    results: Annotated[str | None, cli.unset("PATH")] = None
    """folder of the runs (runs/) and of levers.md (default: results/levers/LEVER)"""
    data_dir: str = "."
    """where optimal.npz and mediocre.npz are (python collect_data.py --quality Q makes them)"""
    stage1_runs: str = "results/runs"
    """tau: the runs folder of the stage 1 w init runs refined (NAME-mediocre-sSEED/checkpoint.pt
    and results.json each; the default holds seeds 0-2 of Table 1's, at 10000 iterations)"""
    stage1_name: str = "stage1_init"
    """tau: the run name of those runs (stage1_init, or stage1_init_nN for reproduce.py's
    --refine-from N)"""
    bc_runs: str = "results/runs"
    """alpha: the runs folder of BC's runs on optimal data (bc-optimal-sSEED), the other end of
    the gap"""
    eval_episodes: int = 10
    """evaluation episodes per layout of each setting"""
    workers: int = max(1, len(os.sched_getaffinity(0)))
    """jobs run in parallel, each with torch on one thread"""
    extra: str = ""
    """extra arguments for every run, one string (e.g. --extra="--batch-size 8")"""


def stage1_run(args: Args, seed: int) -> str:
    return os.path.join(args.stage1_runs, f"{args.stage1_name}-mediocre-s{seed}")


def build_jobs(args: Args) -> list[reproduce.Job]:
    """One job per script, value and seed, seed by seed."""
    dataset, scripts, option = LEVERS[args.lever]
    jobs = []
    for seed in range(args.seeds):
        for value in args.values:
            for name, script in scripts:
                run = f"{name}-{args.lever}{value:g}-{dataset}-s{seed}"
                out = os.path.join(args.results, "runs", run)
                checkpoint = (os.path.join(stage1_run(args, seed), "checkpoint.pt")
                              if args.lever == "tau" else None)
                command = reproduce.train_command(
                    [*script, *(["--stage1"] if checkpoint else [])],
                    os.path.join(args.data_dir, f"{dataset}.npz"), seed, args.iterations, 4,
                    args.eval_episodes, out, f"{option} {value:g} {args.extra}", checkpoint)
                jobs.append(reproduce.Job(run, command, os.path.join(out, "results.json")))
    return jobs


def finished(args: Args) -> dict:
    """{run name: results} of the finished runs under RESULTS/runs."""
    return {os.path.basename(os.path.dirname(path)): results
            for path, results, _ in reproduce.run_results(os.path.join(args.results, "runs"))
            if results is not None}


def cell(values) -> str:
    """Mean +- standard error; the value alone for one seed (it has no standard error)."""
    return reproduce.cell(*reproduce.mean_se(values), len(values)) if values else "-"


def alpha_report(args: Args, runs: dict) -> list[str]:
    """Per alpha: best and last success, the critic's mean Q; then BC and the gap's split."""
    lines = ["| alpha | seeds | best s1 | best s3 | last s1 | last s3 | mean Q |\n"
             "|---|---|---|---|---|---|---|\n"]
    best_s1 = {}
    for value in args.values:
        seeds = [runs[f"td3_bc-alpha{value:g}-optimal-s{seed}"] for seed in range(args.seeds)
                 if f"td3_bc-alpha{value:g}-optimal-s{seed}" in runs]
        best_s1[value] = [r[PROTOCOLS[0]]["best"]["setting_1"] for r in seeds]
        q_means = [r["last_logged"]["charts/q_mean"] for r in seeds
                   if "charts/q_mean" in r.get("last_logged", {})]  # logged every 100 steps
        lines.append(f"| {value:g} | {len(seeds)} | " + " | ".join(
            cell([r[PROTOCOLS[0]][kind][s] for r in seeds])
            for kind in ("best", "last") for s in SETTING_COLUMNS) + f" | {cell(q_means)} |\n")
    bc = reproduce.aggregate(args.bc_runs, names={"BC": "bc"}).get(("BC", "optimal"))
    if bc and best_s1.get(0.0):
        mean = {value: reproduce.mean_se(s)[0] for value, s in best_s1.items() if s}
        q_term = ", ".join(f"{value:g}: {mean[0.0] - m:+.3f}" for value, m in mean.items()
                           if value != 0.0)
        lines.append(f"\nBC (`{args.bc_runs}`, {bc['seeds']} seeds of "
                     f"{bc['curves'][0][-1]['iteration']} iterations), best policies, setting 1: "
                     f"{reproduce.cell(*bc['best']['setting_1'], bc['seeds'])}. "
                     f"The gap to BC, split: BC minus alpha 0 (the deterministic actor's "
                     f"ceiling) {bc['best']['setting_1'][0] - mean[0.0]:+.3f}; alpha 0 minus "
                     f"each alpha (the Q term): {q_term}.\n")
    return lines


def tau_report(args: Args, runs: dict) -> list[str]:
    """Per script and tau: the paired gain over the refined run's last policy, the constraint."""
    lines = ["| row | tau | seeds | last - start s1 | last - start s3 | best - start s1 | "
             "best - start s3 | overrules the imitation model | allowed 1 / 2 / 3+ |\n"
             "|---|---|---|---|---|---|---|---|---|\n"]
    starts = {seed: reproduce.load_results(os.path.join(stage1_run(args, seed), "results.json"))[0]
              for seed in range(args.seeds)}  # the refined runs, read once
    for name, _ in LEVERS["tau"][1]:
        for value in args.values:
            pairs = [(run, starts[seed][PROTOCOLS[0]]["last"]) for seed in range(args.seeds)
                     if starts[seed] and (run := runs.get(f"{name}-tau{value:g}-mediocre-s{seed}"))]
            gains = [cell([run[PROTOCOLS[0]][kind][s] - start[s] for run, start in pairs])
                     for kind in ("last", "best") for s in SETTING_COLUMNS]
            constraint = [run["bcq_constraint"] for run, _ in pairs]
            allowed = " / ".join(
                f"{reproduce.mean_se([c[k] for c in constraint])[0]:.3f}" if constraint else "-"
                for k in ("allowed_1", "allowed_2", "allowed_3_or_more"))
            lines.append(f"| {name} | {value:g} | {len(pairs)} | {' | '.join(gains)} | "
                         f"{cell([c['overrules_imitation'] for c in constraint])} | {allowed} |\n")
    return lines


def write_report(args: Args) -> str:
    runs = finished(args)
    dataset, _, option = LEVERS[args.lever]
    text = [f"# {args.lever} ({option}), {dataset} data\n\nCommand: `python benchmarks/levers.py "
            f"{args.lever} --iterations {args.iterations} --seeds {args.seeds}`"
            + (f" (stage 1 w init: `{args.stage1_runs}/{args.stage1_name}-{dataset}-sSEED`)"
               if args.lever == "tau" else "")
            + f"; cells: mean +- standard error over seeds, \"{PROTOCOLS[0]}\" protocol; a run's "
            f"best policy is its evaluation with the highest setting-1 success.\n\n"]
    text += alpha_report(args, runs) if args.lever == "alpha" else tau_report(args, runs)
    report = "".join(text)
    with open(os.path.join(args.results, "levers.md"), "w") as f:
        f.write(report)
    return report


def main(args: Args) -> None:
    args.values = args.values or DEFAULT_VALUES[args.lever]
    args.results = args.results or os.path.join("results", "levers", args.lever)
    cli.check_writable(args.results, "--results", folder=True)
    if args.lever == "alpha" and any(v < 0 for v in args.values):
        cli.exit_with_error(f"--values {args.values}: alpha >= 0 each")
    if args.lever == "tau" and any(not 0 <= v <= 1 for v in args.values):
        cli.exit_with_error(f"--values {args.values}: tau_BCQ in [0, 1] each")
    dataset = LEVERS[args.lever][0]
    for path in [os.path.join(args.data_dir, f"{dataset}.npz")] + (
            [os.path.join(stage1_run(args, seed), name) for seed in range(args.seeds)
             for name in ("checkpoint.pt", "results.json")] if args.lever == "tau" else []):
        if not os.path.exists(path):
            cli.exit_with_error(f"{path}: no such file" + (
                f"; python collect_data.py --quality {dataset} --out {path} makes it"
                if path.endswith(".npz") else "; run stage 1 w init first (reproduce.py "
                "--rows stage1_init, or --refine-from N)"))
    os.makedirs(args.results, exist_ok=True)
    jobs = build_jobs(args)
    with ThreadPoolExecutor(args.workers) as pool:
        status = reproduce.execute(jobs, lambda job: pool.submit(reproduce.run_job, job),
                                   slots=args.workers)
    print(write_report(args))
    failed = [name for name, s in status.items() if s != "done"]
    if failed:
        sys.exit(f"error: {len(failed)} of {len(jobs)} runs did not finish: {', '.join(failed)} "
                 "(the same command retries them)")


if __name__ == "__main__":
    main(cli.parse(Args))
