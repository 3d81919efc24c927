"""Same seed, same numbers, for one script of each kind: bc.py (flat), hhim.py (hierarchical
imitation) and horible_stage2.py (refinement, from a horible_stage1.py run over the hhim one).

Each runs in process with a fixed seed on the tiny dataset, its evaluations during training on one
layout per setting (--eval-layouts 1; bc twice: both runs must end with identical checkpoint
weights and identical learning curves). The figures of these runs are held against FIGURES: those
of the same runs made with the code before common.py was split into modules and before the world
interface (worlds.py), so that neither is shown to change a number of PointMazeNav-v0. A run's
weights enter as the sum and the sum of absolute values of each network's weights (float64), held
to a relative tolerance of 1e-6 (they show that the evaluations during training leave the
training alone); its final policy, reloaded from checkpoint.pt, is evaluated on all 12 layouts of
each setting with mean actions (the only protocol before the split) and held against the
recorded final evaluation to one episode of the 12 per setting (1/12), so that a machine whose
float rounding differs in the last bits (it can flip a borderline episode of a rollout) does not
fail them. FIGURES were recorded with torch 2.13.0+cpu and mujoco 4.1.0 on the project's 2-core
machines with one torch thread (as the tests run), once per torch CPU capability (AVX512, AVX2);
under other versions or another capability the comparison with FIGURES is skipped (bc's
twice-with-the-same-seed check still runs).
"""

import json
import os

import mujoco
import pytest
import torch

import checkpoints
import evaluation
from conftest import run_main

SEED = 5
TINY = ["--eval-episodes", "1", "--eval-layouts", "1", "--seed", str(SEED)]
FLAT = ["--iterations", "30", "--eval-every", "15", "--batch-size", "32"]
HIERARCHICAL = ["--iterations", "20", "--eval-every", "10", "--batch-size", "16"]

FIGURES_VERSIONS = {"torch": "2.13.0+cpu", "mujoco": "4.1.0"}
# per torch CPU capability (its kernels round differently, and the tiny dataset is collected
# by rollouts), recorded with the code before the split of common.py and before worlds.py: each
# network's weight sums, the iterations of the learning curve, and the final evaluation on all
# 12 layouts of each setting
FIGURES = {
    "AVX512": {
        "bc": {
            "weights": {"net": [-17.414230698047504, 2642.809116501784]},
            "iterations": [15, 30],
            "final": {"setting_1": 0.0, "setting_2": 0.0, "setting_3": 0.0},
        },
        "hhim": {
            "weights": {
                "hl": [-8.590881472016918, 676.4824932654592],
                "ll": [6.689267511430444, 2650.085656823654],
            },
            "iterations": [10, 20],
            "final": {"setting_1": 0.0, "setting_2": 0.0, "setting_3": 0.16666666666666666},
        },
        "horible_stage1": {
            "weights": {
                "hl": [-5.518107498688096, 678.3754037791609],
                "ll": [56.14067049328423, 2659.115237998313],
            },
            "iterations": [10, 20],
            "final": {"setting_1": 0.08333333333333333, "setting_2": 0.0, "setting_3": 0.0},
        },
        "horible_stage2": {
            "weights": {
                "hl": [-0.7112482336797257, 679.3017935380467],
                "ll": [56.14067049328423, 2659.115237998313],
                "imitation": [-5.518107498688096, 678.3754037791609],
            },
            "iterations": [10, 20],
            "final": {"setting_1": 0.08333333333333333, "setting_2": 0.0, "setting_3": 0.0},
        },
    },
    "AVX2": {
        "bc": {
            "weights": {"net": [-10.496293873761715, 2644.4172337224873]},
            "iterations": [15, 30],
            "final": {"setting_1": 0.25, "setting_2": 0.08333333333333333, "setting_3": 0.25},
        },
        "hhim": {
            "weights": {
                "hl": [-10.396678770743165, 675.9106298215083],
                "ll": [8.191915955826516, 2650.072783353852],
            },
            "iterations": [10, 20],
            "final": {"setting_1": 0.0, "setting_2": 0.0, "setting_3": 0.08333333333333333},
        },
        "horible_stage1": {
            "weights": {
                "hl": [-6.6812982958635985, 677.4946178394694],
                "ll": [60.095483793985295, 2659.164793255405],
            },
            "iterations": [10, 20],
            "final": {
                "setting_1": 0.08333333333333333,
                "setting_2": 0.0,
                "setting_3": 0.08333333333333333,
            },
        },
        "horible_stage2": {
            "weights": {
                "hl": [-0.28494842396321474, 678.7201583685455],
                "ll": [60.095483793985295, 2659.164793255405],
                "imitation": [-6.6812982958635985, 677.4946178394694],
            },
            "iterations": [10, 20],
            "final": {
                "setting_1": 0.08333333333333333,
                "setting_2": 0.0,
                "setting_3": 0.08333333333333333,
            },
        },
    },
}


def fingerprint(folder) -> dict:
    """The weights of a run's checkpoint, as (sum, sum of absolute values) per network, and its
    learning curve (one layout per setting)."""
    checkpoint = torch.load(os.path.join(folder, "checkpoint.pt"), map_location="cpu",
                            weights_only=True)
    weights = {}
    for key in ("net", "hl", "ll", "imitation"):
        entry = checkpoint["policy"].get(key)
        if entry:
            flat = torch.cat([v.flatten().double() for v in entry["state_dict"].values()])
            weights[key] = [float(flat.sum()), float(flat.abs().sum())]
    with open(os.path.join(folder, "results.json")) as f:
        curve = json.load(f)["curve"]
    return {"weights": weights, "curve": curve}


@pytest.fixture(scope="module")
def runs(tiny_dataset, tmp_path_factory):
    """{name: [fingerprint of each run]}: bc twice, hhim, stage 1 over it, stage 2 over that."""
    root = tmp_path_factory.mktemp("same_seed")
    shared = [*TINY, "--dataset", tiny_dataset]
    for k in (0, 1):
        run_main("bc.py", *shared, *FLAT, "--out", root / f"bc{k}")
    run_main("hhim.py", *shared, *HIERARCHICAL, "--out", root / "hhim")
    run_main("horible_stage1.py", *shared, *HIERARCHICAL, "--init",
             root / "hhim" / "checkpoint.pt", "--out", root / "horible_stage1")
    run_main("horible_stage2.py", *shared, *HIERARCHICAL, "--stage1",
             root / "horible_stage1" / "checkpoint.pt", "--out", root / "horible_stage2")
    prints = {"bc": [fingerprint(root / f"bc{k}") for k in (0, 1)]}
    for name in ("hhim", "horible_stage1", "horible_stage2"):
        prints[name] = [fingerprint(root / name)]
    for name in prints:  # the final policy on the full setting episodes, as recorded
        policy = checkpoints.load_policy(str(root / ("bc0" if name == "bc" else name) /
                                             "checkpoint.pt"))
        rates = evaluation.evaluate_settings(policy, 1, evaluation.eval_seed(SEED), "mean")
        prints[name][0]["final"] = {f"setting_{s}": r["success_rate"] for s, r in rates.items()}
    return prints


def test_the_same_seed_gives_the_same_weights_and_curve(runs):
    first, second = runs["bc"]
    assert first["weights"] == second["weights"] and first["curve"] == second["curve"]
    assert len(first["curve"]) == 2


@pytest.mark.parametrize("script", ["bc", "hhim", "horible_stage1", "horible_stage2"])
def test_the_figures_are_those_of_the_code_before_the_split(runs, script):
    versions = {"torch": torch.__version__, "mujoco": mujoco.__version__}
    if versions != FIGURES_VERSIONS:
        pytest.skip(f"FIGURES were recorded under {FIGURES_VERSIONS}, this is {versions}")
    capability = torch.backends.cpu.get_cpu_capability()
    if capability not in FIGURES:
        pytest.skip(f"FIGURES were recorded on CPUs with {sorted(FIGURES)}, this one has "
                    f"{capability}")
    got, recorded = runs[script][0], FIGURES[capability][script]
    assert set(got["weights"]) == set(recorded["weights"])
    for key, sums in recorded["weights"].items():
        assert got["weights"][key] == pytest.approx(sums, rel=1e-6), key
    assert [point["iteration"] for point in got["curve"]] == recorded["iterations"]
    for setting, rate in recorded["final"].items():
        assert got["final"][setting] == pytest.approx(rate, abs=1 / 12 + 1e-9), setting
