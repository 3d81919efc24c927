"""Table 1's best policies re-evaluated under setting 2 as the paper defines it (Sect. 5.1).

Setting 2 held every pair of setting 1's start and goal tiles (10-32 moves apart) except setting
1's own pairs; it now holds, as the paper says ("we additionally allow start tiles being goal
tiles and vice versa"), setting 1's pairs and each of them swapped. Runs whose results.json
predates that (no `settings_revision`) were evaluated under the earlier setting 2. This evaluates
each such run's `best_sampled.pt` (its best policy under the headline "sampled" protocol) on the
current setting 2, with the episodes per layout, layouts, evaluation seed and protocol of the
run's own evaluations. It writes `setting2.json` (per run: the recorded and the new setting-2
success) and `setting2.md` (the best policies' setting-2 means before and after, beside the
paper's; the fidelity figures and the setting-2 verdicts of H.1 and H.2 with setting 2
replaced). With `--check-setting-1` it also re-evaluates setting 1 (unchanged) of seed 0's runs,
which must give the recorded figures up to machine rounding: the check that the re-evaluation
runs the runs' own evaluation. Resumable: a run already in setting2.json is not evaluated again.

    python benchmarks/setting2.py --results results --workers 2 --check-setting-1
"""

from __future__ import annotations

import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Annotated, ClassVar

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import checkpoints  # noqa: E402
import cli  # noqa: E402
import evaluation  # noqa: E402
import reproduce  # noqa: E402

HEADLINE = evaluation.PROTOCOLS[0]


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"workers": cli.AT_LEAST_1}
    results: str = "results"
    """a reproduce.py results folder: its runs/*/best_sampled.pt and results.json"""
    out: Annotated[str | None, cli.unset("PATH")] = None
    """where setting2.json and setting2.md go (default: RESULTS/setting2)"""
    workers: int = 2
    """evaluations run in parallel, each in its own process with one torch thread"""
    check_setting_1: bool = False
    """also re-evaluate setting 1 of the seed-0 runs against their recorded figure"""


def evaluate_run(folder: str, settings: tuple) -> dict:
    """{setting: success} of `folder`'s best_sampled.pt under the headline protocol, with the
    run's own --eval-episodes, --eval-layouts (all 12 for a checkpoint from before the option)
    and evaluation seed."""
    import torch
    torch.set_num_threads(1)
    path = os.path.join(folder, f"best_{HEADLINE}.pt")
    run_args = checkpoints.load_checkpoint(path)["args"]
    policy = checkpoints.load_policy(path)
    seed, layouts = (evaluation.eval_seed(run_args["seed"]),
                     run_args.get("eval_layouts") or evaluation.NUM_DATA_LAYOUTS)
    return {f"setting_{s}": evaluation.evaluate(
        policy, *evaluation.setting_episodes(s, run_args["eval_episodes"], seed, layouts=layouts),
        HEADLINE)["success_rate"] for s in settings}


def write_json(path: str, record: dict) -> None:
    with open(f"{path}.tmp", "w") as f:
        json.dump(record, f, indent=2, sort_keys=True)
    os.replace(f"{path}.tmp", path)


def reevaluate(args: Args, record: dict, record_path: str) -> None:
    """Evaluate every run of a Table 1 row that predates the revision and is not yet in
    `record`."""
    from tqdm import tqdm
    runs = os.path.join(args.results, "runs")
    table_runs = {name for name, *_ in reproduce.ROWS.values()}  # not the HHIM inits
    todo = {}
    for path, results, problem in reproduce.run_results(runs):
        folder, name = os.path.dirname(path), os.path.basename(os.path.dirname(path))
        if (problem or "settings_revision" in results or name in record
                or name.split("-")[0] not in table_runs
                or not os.path.exists(os.path.join(folder, f"best_{HEADLINE}.pt"))):
            continue
        settings = (1, 2) if args.check_setting_1 and name.endswith("-s0") else (2,)
        todo[name] = (folder, settings, results[HEADLINE]["best"])
    with (ProcessPoolExecutor(args.workers) as pool,
          tqdm(total=len(todo), desc="setting 2") as bar):
        futures = {pool.submit(evaluate_run, folder, settings): name
                   for name, (folder, settings, _) in todo.items()}
        for future in as_completed(futures):
            name = futures[future]
            recorded = todo[name][2]
            record[name] = {"after": future.result(),
                            "before": {s: recorded[s] for s in ("setting_1", "setting_2")}}
            write_json(record_path, record)
            bar.update()


def reevaluated(table: dict, row: str, dataset: str, record: dict) -> list[str]:
    """The run names of `row` and `dataset` in `table` when `record` holds every one of them
    (else none)."""
    names = [f"{reproduce.ROWS[row][0]}-{dataset}-s{seed}"
             for seed in table.get((row, dataset), {}).get("by_seed", {})]
    return names if all(name in record for name in names) else []


def replaced(table: dict, record: dict) -> dict:
    """Table 1 (reproduce.aggregate, headline protocol) with every best policy's setting 2 the
    re-evaluated one, for the rows and datasets whose every seed was re-evaluated."""
    table = {key: {**entry, "best": dict(entry["best"])} for key, entry in table.items()}
    for (row, dataset), entry in table.items():
        if names := reevaluated(table, row, dataset, record):
            entry["best"]["setting_2"] = reproduce.mean_se(
                [record[name]["after"]["setting_2"] for name in names])
    return table


def report(args: Args, record: dict) -> str:
    table = reproduce.aggregate(os.path.join(args.results, "runs"), HEADLINE)
    after = replaced(table, record)
    with open(os.path.join(reproduce.ROOT, "paper_table1.json")) as f:
        paper = json.load(f)["rows"]
    lines = [f"# Table 1's best policies under the paper's setting 2\n\n"
             f"Command: `python benchmarks/setting2.py --results {args.results}"
             f"{' --check-setting-1' if args.check_setting_1 else ''}`; {len(record)} runs "
             f"re-evaluated. Best policies (`best_{HEADLINE}.pt`, protocol \"{HEADLINE}\"), mean "
             f"+- standard error over seeds of the setting-2 success; before: the runs' own "
             f"evaluation under the earlier setting 2 (every pair of setting 1's tiles but "
             f"setting 1's own), after: setting 1's pairs and their swaps (Sect. 5.1); [the "
             f"paper's value]; the change, after minus before paired by seed ('*': more than 2 "
             f"standard errors from 0).\n\n| row | optimal, before | optimal, after | change | "
             f"mediocre, before | mediocre, after | change |\n|---|---|---|---|---|---|---|\n"]
    for row in (row for row in reproduce.ROWS if row in paper):  # beyond the paper: none
        cells = []
        for d, dataset in enumerate(reproduce.DATASETS):
            names = reevaluated(table, row, dataset, record)
            if not names:
                cells += ["-", "-", "-"]
                continue
            (b, bse), (a, ase) = (t[row, dataset]["best"]["setting_2"] for t in (table, after))
            change, se = reproduce.mean_se([record[name]["after"]["setting_2"]
                                            - record[name]["before"]["setting_2"] for name in names])
            seeds = table[row, dataset]["seeds"]
            cells += [reproduce.cell(b, bse, seeds),
                      f"{reproduce.cell(a, ase, seeds)} [{paper[row][3 * d + 1][0]:.3f}]",
                      reproduce.cell(change, se, len(names), signed=True)
                      + (" *" if abs(change) > 2 * se > 0 else "")]
        lines.append(f"| {row} | {' | '.join(cells)} |\n")
    lines.append("\n| fidelity (48 cells, best policies' means) | before | after |\n"
                 "|---|---|---|\n")
    figures = [reproduce.fidelity(t, paper) for t in (table, after)]
    lines.append(f"| cells within 0.10 of the paper | {figures[0]['within_0.10']}/"
                 f"{figures[0]['cells']} | {figures[1]['within_0.10']}/{figures[1]['cells']} |\n")
    lines.append(f"| mean absolute deviation | {figures[0]['mean_absolute_deviation']:.3f} | "
                 f"{figures[1]['mean_absolute_deviation']:.3f} |\n")
    lines.append(f"| row orderings as in the paper | {figures[0]['orderings']:.2f} | "
                 f"{figures[1]['orderings']:.2f} |\n")
    verdicts = [[line for line in reproduce.verdicts(t) if ", 2)" in line]
                for t in (table, after)]
    lines.append("\nThe setting-2 comparisons of H.1-H.3, before -> after:\n\n")
    lines += [f"- {b.split(': ')[0]}: {b.split(': ', 1)[1]} -> {a.split(': ', 1)[1]}\n"
              for b, a in zip(*verdicts)]
    checked = {name: r for name, r in record.items() if "setting_1" in r["after"]}
    if checked:
        same = sum(r["after"]["setting_1"] == r["before"]["setting_1"] for r in checked.values())
        largest = max(abs(r["after"]["setting_1"] - r["before"]["setting_1"])
                      for r in checked.values())
        mean, size = (sum(f(r["after"]["setting_1"] - r["before"]["setting_1"])
                          for r in checked.values()) / len(checked) for f in (float, abs))
        lines.append(f"\nThe check (`--check-setting-1`): setting 1 re-evaluated for "
                     f"{len(checked)} seed-0 runs gives the recorded figure in {same}; the "
                     f"difference is {mean:+.3f} on average, {size:.3f} in size, at most "
                     f"{largest:.3f} (one episode of 120 is 0.008).\n")
    return "".join(lines)


def main(args: Args) -> None:
    out = args.out or os.path.join(args.results, "setting2")
    cli.check_writable(out, "--out", folder=True)
    if not reproduce.aggregate(os.path.join(args.results, "runs")):
        cli.exit_with_error(f"--results {args.results}: no finished runs in its runs/")
    os.makedirs(out, exist_ok=True)
    record_path = os.path.join(out, "setting2.json")
    record = {}
    if os.path.exists(record_path):
        with open(record_path) as f:
            record = json.load(f)
    reevaluate(args, record, record_path)
    text = report(args, record)
    with open(os.path.join(out, "setting2.md"), "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main(cli.parse(Args))
