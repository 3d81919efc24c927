"""The two MLP input forms side by side: two `reproduce.py` results folders, one per form.

For each protocol (the headline first), each row and dataset, the best policies' success in the
three settings under the relative form and under the paper form, and the paper form's change on
setting 1. Then the rule that decides the default form: the paper's form becomes the default if,
under the headline protocol, no row loses more than 0.10 on setting 1 against the relative form
(on either dataset). Also writes the table as Markdown to --out.

    python reproduce.py --preset paper --seeds 1 --results results/pilot/relative
    python reproduce.py --preset paper --seeds 1 --mlp-input paper --results results/pilot/paper
    python benchmarks/compare_inputs.py --relative results/pilot/relative --paper results/pilot/paper
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Annotated

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import cli  # noqa: E402
import reproduce  # noqa: E402
from evaluation import PROTOCOLS  # noqa: E402

MAX_LOSS = 0.10  # the most a row may lose on setting 1 for the paper form to become the default


@dataclass
class Args:
    relative: str
    """the results folder of the relative form (its runs/ holds the finished runs)"""
    paper: str
    """the results folder of the paper form"""
    out: Annotated[str | None, cli.unset("PATH")] = None
    """also write the table (Markdown) here"""


def cells(entry: dict | None) -> str:
    if entry is None:
        return "-"
    return " / ".join(f"{entry['best'][s][0]:.3f}" for s in reproduce.SETTINGS)


def compare(relative: str, paper: str) -> tuple[str, list]:
    """The Markdown table and, under the headline protocol, the (row, dataset, setting-1 change)
    of every row of the paper's with both forms finished."""
    text, changes = [], []
    for protocol in PROTOCOLS:
        tables = {form: reproduce.aggregate(os.path.join(folder, "runs"), protocol)
                  for form, folder in (("relative", relative), ("paper", paper))}
        text.append(f"\n### Protocol \"{protocol}\": best policies, settings 1 / 2 / 3\n\n"
                    "| row | dataset | relative | paper | paper - relative, setting 1 |\n"
                    "|---|---|---|---|---|\n")
        for row in reproduce.PAPER_ROWS:
            for dataset in reproduce.DATASETS:
                ours = {form: table.get((row, dataset)) for form, table in tables.items()}
                change = "-"
                if all(ours.values()):
                    delta = (ours["paper"]["best"]["setting_1"][0]
                             - ours["relative"]["best"]["setting_1"][0])
                    change = f"{delta:+.3f}"
                    if protocol == PROTOCOLS[0]:
                        changes.append((row, dataset, delta))
                text.append(f"| {row} | {dataset} | {cells(ours['relative'])} | "
                            f"{cells(ours['paper'])} | {change} |\n")
    return "".join(text), changes


def main(args: Args) -> None:
    if args.out:
        cli.check_writable(args.out, "--out")
    table, changes = compare(args.relative, args.paper)
    if not changes:
        cli.exit_with_error(f"no row has finished runs in both {args.relative}/runs and "
                            f"{args.paper}/runs")
    worst = min(changes, key=lambda change: change[2])
    cells_wanted = len(reproduce.PAPER_ROWS) * len(reproduce.DATASETS)
    complete = len(changes) == cells_wanted
    verdict = (f"Under the headline protocol ({PROTOCOLS[0]}), the largest setting-1 loss of the "
               f"paper form is {worst[2]:+.3f} ({worst[0]}, {worst[1]}); rule: the paper form "
               f"becomes the default if no row loses more than {MAX_LOSS:.2f}: "
               + ("it does" if worst[2] >= -MAX_LOSS else "the relative form stays")
               + ("" if complete
                  else f" (only {len(changes)} of {cells_wanted} rows finished in both)") + ".")
    report = table + "\n" + verdict + "\n"
    print(report)
    if args.out:
        with open(args.out, "w") as f:
            f.write(report)


if __name__ == "__main__":
    main(cli.parse(Args))
