"""An animated GIF of one evaluation episode, played by one or more policies side by side.

The episode is the evaluation's: episode --episode of setting --setting among those that a run
with --seed and --eval-episodes evaluates (evaluation.setting_episodes at
evaluation.eval_seed(seed)), run as evaluation.evaluate runs it: evaluation.rollout of all the
setting's episodes in one batch, the same reset seeds, and episode --episode picked out (run
alone it would round differently and drift).
One panel per --checkpoint, titled with the checkpoint's algorithm: walls, the goal tile (green),
the agent (red, heading in white) and its trail (blue), the prior's shortest path from the agent's
tile to the goal (light blue) and, for a hierarchical policy, the HL's current sub-goal tile
(orange frame). A panel whose episode has ended keeps its last frame, framed green on success and
red on failure.

    python render_rollout.py --checkpoint runs/horible_vrn-optimal-s0/checkpoint.pt \\
        --checkpoint runs/bc-optimal-s0/checkpoint.pt --out rollout.gif
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import numpy as np
import tyro
from PIL import Image, ImageDraw

import checkpoints
import cli
import common
import evaluation
from env_pointmaze import render_topdown

BACKGROUND = (235, 235, 235)  # render_topdown's free tiles
PATH, TRAIL, SUBGOAL = (170, 210, 250), (40, 90, 200), (255, 140, 0)
SUCCESS, FAILURE = (60, 180, 75), (200, 40, 40)
TITLE, GAP, BORDER = 16, 4, 3  # pixels: title band, space between panels, outcome frame


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"setting": cli.Range(1, 3), "episode": cli.NON_NEGATIVE,
                              "seed": cli.NON_NEGATIVE, "eval_episodes": cli.AT_LEAST_1,
                              "every": cli.AT_LEAST_1, "fps": cli.AT_LEAST_1,
                              "tile_pixels": cli.Range(4)}
    checkpoint: Annotated[list[str], tyro.conf.UseAppendAction]
    """a checkpoint of any training script; give it once per panel (e.g. HORIBLe-VRN's, then
    BC's)"""
    setting: int = 3
    """the evaluation setting of the episode (3: a held-out layout)"""
    episode: int = 0
    """index of the episode among the setting's evaluation episodes"""
    seed: int = 0
    """the --seed of the run whose evaluation episode this is (evaluation.eval_seed)"""
    eval_episodes: int = 10
    """the run's --eval-episodes (episodes per layout), which fix the setting's episodes"""
    protocol: Literal["sampled", "mean"] = "sampled"
    """how the Gaussian policies act: sampled actions (the headline protocol) or their means
    (evaluation.PROTOCOLS)"""
    out: str = "rollout.gif"
    """where to write the GIF"""
    every: int = 2
    """draw every this many env steps (0.1 s each)"""
    fps: int = 10
    """GIF frames per second"""
    tile_pixels: int = 12
    """pixels per tile side (a panel is 25 tiles wide)"""


class Recorder(evaluation.Policy):
    """Drives `policy` for evaluation.rollout, keeping the HL's sub-goal tiles (B, 2) of every
    step."""

    def __init__(self, policy: evaluation.Policy):
        self.policy, self.subgoals = policy, []

    def reset(self, obs: dict, protocol: str = "mean", seed: int = 0) -> None:
        self.policy.reset(obs, protocol, seed)

    def act(self, obs: dict) -> np.ndarray:
        actions = self.policy.act(obs)
        if isinstance(self.policy, evaluation.HierarchicalPolicy):
            policy = self.policy
            self.subgoals.append(policy.segment_tiles + common.DIRECTIONS[policy.options])
        return actions


def play(policy: evaluation.Policy, episodes: list, reset_seed: int, k: int,
         protocol: str = "mean") -> dict:
    """Episode k as the evaluation runs it, in the batch of all `episodes` (a rollout of the episode
    alone rounds differently and drifts from it): its T + 1 states, the sub-goal of each step
    (None for a flat policy), success and length."""
    recorder = Recorder(policy)
    result = evaluation.rollout(recorder, episodes, reset_seed, record=True, protocol=protocol)
    steps, length = result.transitions, int(result.lengths[k])
    states = np.concatenate([steps["observations"][k], steps["next_observations"][k][-1:]])
    return {"states": states,
            "subgoals": np.array(recorder.subgoals)[:length, k] if recorder.subgoals else None,
            "success": bool(result.successes[k]), "length": length}


def prior_path(prior: np.ndarray, tile) -> list:
    """The tiles from `tile` to the goal, each the best neighbour (N, E, S, W first) of the last."""
    path = [tuple(int(v) for v in tile)]
    while prior[path[-1]] < 0:
        i, j = path[-1]
        nxt = max(((i + di, j + dj) for di, dj in common.DIRECTIONS), key=lambda t: prior[t])
        if prior[nxt] <= prior[path[-1]]:
            break
        path.append(nxt)
    return path


def tile_view(image: np.ndarray, tile, px: int) -> np.ndarray:
    """The pixels of a tile (north up), a view into `image`."""
    row = (common.GRID - 1 - int(tile[1])) * px
    return image[row:row + px, int(tile[0]) * px:(int(tile[0]) + 1) * px]


def trail_pixels(states: np.ndarray, px: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) pixels of the trail, 2 px thick, and the step at which each appears."""
    xy = states[:, :2] * px
    fractions = np.linspace(0, 1, px, endpoint=False)
    points = xy[:-1, None] + fractions[None, :, None] * np.diff(xy, axis=0)[:, None]
    steps = np.repeat(np.arange(1, len(xy)), px)
    cols, rows = points.reshape(-1, 2).T
    rows = common.GRID * px - rows
    pixels = np.stack([rows, cols], axis=1).astype(np.int64)
    pixels = np.concatenate([pixels, pixels + [1, 0], pixels + [0, 1], pixels + [1, 1]])
    return np.clip(pixels, 0, common.GRID * px - 1), np.tile(steps, 4)


def draw_panel(run: dict, layout, goal, prior, t: int, px: int, trail) -> np.ndarray:
    """The maze image of one panel at state index t (the last state once the episode ended)."""
    t = min(t, run["length"])
    base = render_topdown(layout, goal, np.zeros((0, 6)), px)
    image = base.copy()
    for tile in prior_path(prior, common.tile_of(run["states"][t, :2]))[:-1]:
        view = tile_view(image, tile, px)
        view[(view == BACKGROUND).all(axis=-1)] = PATH
    pixels, steps = trail
    rows, cols = pixels[steps <= t].T
    image[rows, cols] = TRAIL
    if run["subgoals"] is not None and t < run["length"]:
        view, width = tile_view(image, run["subgoals"][t], px), max(2, px // 6)
        view[:width], view[-width:], view[:, :width], view[:, -width:] = (SUBGOAL,) * 4
    agent = render_topdown(layout, goal, run["states"][t:t + 1], px)
    drawn = (agent != base).any(axis=-1)
    image[drawn] = agent[drawn]
    if t == run["length"]:
        colour = SUCCESS if run["success"] else FAILURE
        image[:BORDER], image[-BORDER:], image[:, :BORDER], image[:, -BORDER:] = (colour,) * 4
    return image


def outcome(run: dict) -> str:
    return f"{'success' if run['success'] else 'failure'} in {run['length']} steps"


def main(args: Args) -> None:
    if not args.checkpoint:
        cli.exit_with_error("--checkpoint PATH is required (once per panel)")
    cli.check_writable(args.out, "--out")
    loaded = [checkpoints.load_checkpoint_or_exit(path) for path in args.checkpoint]
    episodes, reset_seed = evaluation.setting_episodes(args.setting, args.eval_episodes,
                                                       evaluation.eval_seed(args.seed))
    if args.episode >= len(episodes):
        cli.exit_with_error(f"--episode {args.episode}: setting {args.setting} has "
                            f"{len(episodes)} evaluation episodes (0..{len(episodes) - 1})")
    episode = episodes[args.episode]
    layout, goal = common.layout_array(episode[0]), episode[2]
    prior, px = common.cached_prior(layout, goal), args.tile_pixels
    runs = [play(checkpoints.policy_from_entry(c["policy"]), episodes, reset_seed, args.episode,
                 args.protocol)
            for c in loaded]
    trails = [trail_pixels(run["states"], px) for run in runs]
    last = max(run["length"] for run in runs)
    times = sorted({*range(0, last + 1, args.every), last})
    size = common.GRID * px
    frames = []
    for t in times:
        canvas = Image.new("RGB", (len(runs) * (size + GAP) - GAP, TITLE + size), "white")
        draw = ImageDraw.Draw(canvas)
        for k, (run, checkpoint, trail) in enumerate(zip(runs, loaded, trails)):
            left = k * (size + GAP)
            canvas.paste(Image.fromarray(draw_panel(run, layout, goal, prior, t, px, trail)),
                         (left, TITLE))
            status = outcome(run) if t >= run["length"] else f"step {t}"
            draw.text((left + 2, 2), f"{checkpoint['algorithm']}: {status}", fill="black")
        frames.append(canvas)
    durations = [round(1000 / args.fps)] * (len(frames) - 1) + [2000]  # hold the end
    frames[0].save(args.out, save_all=True, append_images=frames[1:], duration=durations, loop=0)
    lid, start, _ = episode
    print(f"wrote {args.out}: setting {args.setting} episode {args.episode} (layout {lid}, "
          f"start {tuple(start)}, goal {tuple(goal)}), {len(frames)} frames")
    for path, checkpoint, run in zip(args.checkpoint, loaded, runs):
        print(f"  {checkpoint['algorithm']} ({path}): {outcome(run)}")


if __name__ == "__main__":
    main(cli.parse(Args))
