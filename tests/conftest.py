import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def run_script(*args, timeout=300, env=None):
    """Run a top-level script of the project as a subprocess (`env`: extra environment
    variables); returns the CompletedProcess."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A real (small) optimal dataset: 1 rollout per setting-1 pair, collected by the CLI."""
    path = tmp_path_factory.mktemp("data") / "tiny.npz"
    result = run_script("collect_data.py", "--collector", "scripted", "--rollouts-per-pair", "1",
                        "--out", str(path), "--eval-episodes", "0")
    assert result.returncode == 0, result.stderr
    return str(path)


@pytest.fixture
def rng():
    return np.random.default_rng(0)
