"""Fig. 3: the LL behaviour of a hierarchical checkpoint under each fixed HL action.

In an empty maze (walls on the outer ring only) the agent starts at rest in the centre of the
centre tile with each of 4 orientations (0, pi/2, pi, -pi/2) and runs the checkpoint's LL policy
with the HL action held at o for the whole rollout. The sub-goal follows the architecture of
Sect. 3.2: the tile in direction o of the tile where the current HL action began, re-targeted at
every tile change (and after H steps), so an LL that has learned "move North" keeps moving North.
One colour per option (Fig. 3: blue, red, green, orange).

    python plot_options.py --checkpoint runs/stage1_init-optimal-s0/checkpoint.pt --out fig3a.png
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np
import torch
from matplotlib.figure import Figure

import checkpoints
import cli
import common
import evaluation
import networks
from env_pointmaze import PointMazeEnv

ORIENTATIONS = (0.0, np.pi / 2, np.pi, -np.pi / 2)
COLOURS = ("tab:blue", "tab:red", "tab:green", "tab:orange")  # North, East, South, West
CENTRE = (common.GRID // 2, common.GRID // 2)
GOAL = (1, 1)  # far from the straight lines through the centre; only the unused HL input sees it


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"steps": cli.AT_LEAST_1}
    checkpoint: str
    """a checkpoint of any hierarchical script (hhim, stage 1, stage 2, hbcq)"""
    out: str = "options.png"
    """where to write the PNG"""
    steps: int = 30
    """LL steps of each rollout (0.1 s each)"""


def empty_layout() -> np.ndarray:
    layout = np.zeros((common.GRID, common.GRID), dtype=bool)
    layout[[0, -1], :] = layout[:, [0, -1]] = True
    return layout


def option_trajectories(low_level, steps: int, mlp_input: str = "relative") -> np.ndarray:
    """(O, 4, steps + 1, 2) positions of the rollouts; `low_level(features, noise) -> actions`
    over the MLP input of form `mlp_input`."""
    layout = empty_layout()
    paths = np.zeros((common.NUM_OPTIONS, len(ORIENTATIONS), steps + 1, 2))
    for option in range(common.NUM_OPTIONS):
        envs = [PointMazeEnv() for _ in ORIENTATIONS]
        for env, theta in zip(envs, ORIENTATIONS):
            env.reset(seed=0, options={"layout": layout, "start": CENTRE, "goal": GOAL})
            env.data.qpos[:] = [*common.tile_center(CENTRE), theta]
            mujoco.mj_forward(env.model, env.data)
        obs = {"state": np.stack([env.state() for env in envs]),
               "goal": np.tile(GOAL, (len(envs), 1)), "layout": np.stack([layout] * len(envs))}
        policy = evaluation.HierarchicalPolicy(lambda z, o=option: np.full(len(z), o), low_level,
                                               mlp_input=mlp_input)
        policy.reset(obs)
        for t in range(steps):
            paths[option, :, t] = obs["state"][:, :2]
            actions = np.clip(policy.act(obs), -1.0, 1.0)
            obs["state"] = np.stack([env.step(a)[0]["state"] for env, a in zip(envs, actions)])
        paths[option, :, steps] = obs["state"][:, :2]
    return paths


def plot(paths: np.ndarray, title: str, out: str) -> None:
    """The paths on the maze, zoomed to the tiles they reach (at least 4 around the centre)."""
    fig = Figure(figsize=(6, 6))
    ax = fig.subplots()
    ax.imshow(empty_layout().T, origin="lower", extent=(0, common.GRID, 0, common.GRID),
              cmap="Greys", vmin=0, vmax=1.5)
    ax.vlines(range(common.GRID + 1), 0, common.GRID, color="0.85", linewidth=0.5)  # tiles
    ax.hlines(range(common.GRID + 1), 0, common.GRID, color="0.85", linewidth=0.5)
    for option, colour in enumerate(COLOURS):
        for k, path in enumerate(paths[option]):
            ax.plot(path[:, 0], path[:, 1], color=colour, linewidth=1.5,
                    label=f"o = {option}: {common.OPTION_NAMES[option]}" if k == 0 else None)
    ax.plot(*common.tile_center(CENTRE), "k.", markersize=8)
    reach = max(4, int(np.ceil(np.abs(paths - common.tile_center(CENTRE)).max())) + 1)
    low, high = max(0, CENTRE[0] - reach), min(common.GRID, CENTRE[0] + 1 + reach)
    ax.set(xlim=(low, high), ylim=(low, high), aspect="equal", title=title,
           xlabel="x (East)", ylabel="y (North)")
    ax.legend(loc="lower right", fontsize=8)
    fig.savefig(out, dpi=150, bbox_inches="tight")


def main(args: Args) -> None:
    cli.check_writable(args.out, "--out")
    checkpoint = checkpoints.load_checkpoint_or_exit(args.checkpoint)
    if checkpoint["policy"]["kind"] != "hierarchical":
        cli.exit_with_error(f"{args.checkpoint}: a '{checkpoint['algorithm']}' checkpoint has "
                            "no LL policy conditioned on HL actions")
    ll = networks.build_network(checkpoint["policy"]["ll"])

    def low_level(features: np.ndarray, noise=None) -> np.ndarray:  # the mean action
        with torch.no_grad():
            return ll.action(torch.as_tensor(features)).numpy()

    paths = option_trajectories(low_level, args.steps, ll.mlp_input)
    plot(paths, f"{checkpoint['algorithm']}: LL behaviour per HL action", args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main(cli.parse(Args))
