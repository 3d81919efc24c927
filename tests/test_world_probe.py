"""benchmarks/world_probe.py: the patch reaches the compiled MuJoCo model, bad names are refused,
and a tiny pre-training prints both HL figures."""

import os
import re
import sys

import pytest

import env_pointmaze
from conftest import ROOT, run_script

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import world_probe  # noqa: E402


def test_patch_world_reaches_the_compiled_model():
    old = world_probe.patch_world(["DAMPING_XY=0.15", "ROTATION_GEAR=4"])
    try:
        env = env_pointmaze.PointMazeEnv()
        env.reset(seed=0, options={"layout": 0})
        assert env.model.dof_damping[0] == pytest.approx(0.15)
        assert env.model.actuator_gear[1, 0] == pytest.approx(4.0)
    finally:
        for name, value in old.items():
            setattr(env_pointmaze, name, value)
        env_pointmaze._compiled_model.cache_clear()
    env = env_pointmaze.PointMazeEnv()
    env.reset(seed=0, options={"layout": 0})
    assert env.model.dof_damping[0] == pytest.approx(env_pointmaze.DAMPING_XY)


def test_patch_world_refuses_an_unknown_name_or_value(capsys):
    for bad in ("GRID=3", "DAMPING_XY=fast"):
        with pytest.raises(SystemExit) as exit_info:
            world_probe.patch_world([bad])
        assert exit_info.value.code == 2 and bad in capsys.readouterr().err


def test_tiny_probe_prints_both_figures(tmp_path):
    result = run_script("benchmarks/world_probe.py", "--set", "DAMPING_XY=0.15", "--out",
                        str(tmp_path / "probe"), "--pretrain-steps", "400", "--eval-episodes", "1")
    assert result.returncode == 0, result.stderr
    figures = re.search(r"DAMPING_XY=0.15: .* prior-following HL ([0-9.]+), velocity tie-break "
                        r"HL ([0-9.]+)", result.stdout)
    assert figures and all(0 <= float(rate) <= 1 for rate in figures.groups())
    assert os.path.exists(tmp_path / "probe" / "checkpoint_0000400.pt")
