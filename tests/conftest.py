import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def pytest_configure(config):
    """One torch thread per test process, as reproduce.py gives each job: the workers of
    pytest-xdist already take the cores."""
    import torch
    torch.set_num_threads(1)


def run_script(*args, timeout=300, env=None):
    """Run a top-level script of the project as a subprocess (`env`: extra environment
    variables); returns the CompletedProcess."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


def run_main(script: str, *argv) -> None:
    """Run a top-level script's `main` in this process on the command line `argv`, as its
    `__main__` does (a subprocess adds only the interpreter's start-up where the test checks the
    script's outputs, not its exit status or stderr)."""
    import importlib

    import cli
    module = importlib.import_module(script.removesuffix(".py"))
    module.main(cli.parse(module.Args, [str(arg) for arg in argv]))


def main_exit(capsys, script: str, *argv) -> tuple[int, str]:
    """run_main of a command line that the script refuses: (its exit status, its stderr)."""
    with pytest.raises(SystemExit) as exit_info:
        run_main(script, *argv)
    return exit_info.value.code, capsys.readouterr().err


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A real (small) optimal dataset: 1 rollout per setting-1 pair of the scripted expert."""
    path = tmp_path_factory.mktemp("data") / "tiny.npz"
    run_main("collect_data.py", "--collector", "scripted", "--rollouts-per-pair", "1",
             "--out", path, "--eval-episodes", "0")
    return str(path)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def pytest_collection_modifyitems(items):
    """The end-to-end reproduce test first: it is the longest file, and with one worker per core
    (pytest-xdist, a file per worker) the others then fill the second core beside it."""
    items.sort(key=lambda item: item.nodeid.split("::")[0] != "tests/test_reproduce.py")
