"""The command-line conventions every script keeps: one-line errors, numeric ranges, outputs
that can be written.

A script parses its dataclass `Args` with `cli.parse(Args)` (tyro, then the ranges of
`Args.RANGES`); a bad input ends with one line `error: ...` on stderr and exit status 2, before
any work.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass


def exit_with_error(message: str) -> None:
    """End a CLI with a one-line error on stderr and exit status 2 (bad input), no traceback."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


@dataclass(frozen=True)
class Range:
    """The valid values of a numeric argument: low <= value <= high (low < value when
    `open_low`), None = unbounded; a float must also be finite."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False

    def holds(self, value) -> bool:
        above = self.low is None or (value > self.low if self.open_low else value >= self.low)
        return math.isfinite(value) and above and (self.high is None or value <= self.high)

    def __str__(self) -> str:
        if self.high is None:
            return f"{'>' if self.open_low else '>='} {self.low}"
        if self.low is None:
            return f"<= {self.high}"
        return f"in {'(' if self.open_low else '['}{self.low}, {self.high}]"


AT_LEAST_1, NON_NEGATIVE, POSITIVE = Range(1), Range(0), Range(0, open_low=True)
UNIT, UNIT_OPEN_LOW = Range(0, 1), Range(0, 1, open_low=True)  # [0, 1], (0, 1]


def check_ranges(args) -> None:
    """Refuse the first argument outside its range in `type(args).RANGES` {field: Range}, when
    the dataclass has one (a None value, an option left unset, passes)."""
    for name, valid in getattr(type(args), "RANGES", {}).items():
        value = getattr(args, name)
        if value is not None and not valid.holds(value):
            exit_with_error(f"--{name.replace('_', '-')} {value}: must be {valid}")


def unset(metavar: str):
    """tyro's settings for an option whose default None its docstring explains, as in
    `out: Annotated[str | None, cli.unset("PATH")] = None`: --help shows `metavar` and the
    docstring's default, not tyro's `{None}|STR ... (default: None)` beside it."""
    import tyro
    return tyro.conf.arg(metavar=metavar, help_behavior_hint="")


def purpose(args_type) -> str | None:
    """The first paragraph of the docstring of the module that defines `args_type`: what the
    script does, which --help shows first."""
    doc = sys.modules[args_type.__module__].__doc__
    return " ".join(doc.strip().split("\n\n")[0].split()) if doc else None


def _join_docstring_lines() -> None:
    """Make tyro show each paragraph of a field docstring as one paragraph in --help. tyro 1.0
    joins a docstring's lines before it dedents them, and starts a new line wherever a line does
    not begin with a letter, so every indented line of a docstring would break the text there."""
    import inspect
    try:
        from tyro import _strings  # private: without it, --help keeps the docstrings' breaks
    except ImportError:
        return

    def paragraphs(text: str) -> str:
        blocks = inspect.cleandoc(text).split("\n\n")
        return "\n\n".join(" ".join(block.split()) for block in blocks)
    _strings.remove_single_line_breaks = paragraphs


def parse(args_type, argv: list | None = None):
    """Parse the command line (`argv`, default sys.argv) into the dataclass `args_type` (--help
    opens with the script's purpose) and refuse out-of-range numbers (its RANGES) with one line
    and exit status 2."""
    import tyro
    _join_docstring_lines()
    args = tyro.cli(args_type, args=argv, description=purpose(args_type))
    check_ranges(args)
    return args


def check_writable(path: str, flag: str, folder: bool = False) -> None:
    """Refuse, before any work, an output that cannot be written: the file `path` (its directory
    must exist), or with `folder` the folder `path` (created when missing, inside its nearest
    existing ancestor). A file is created and removed there to make sure."""
    import tempfile
    if folder:
        where = os.path.abspath(path)
        while not os.path.exists(where):
            where = os.path.dirname(where)
        if not os.path.isdir(where):
            exit_with_error(f"{flag} {path}: {where} is not a directory")
    else:
        where = os.path.dirname(os.path.abspath(path))
        if os.path.isdir(path):
            exit_with_error(f"{flag} {path}: is a directory")
        if not os.path.isdir(where):
            exit_with_error(f"{flag} {path}: no such directory {where}")
    try:
        with tempfile.TemporaryFile(dir=where):
            pass
    except OSError as error:
        exit_with_error(f"{flag} {path}: cannot write in {where} ({error.strerror})")
