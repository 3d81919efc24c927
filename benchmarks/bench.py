"""Throughput of the maze world, the expert collector, evaluation and the training steps.

    python benchmarks/bench.py                 # about 1-2 minutes on 2 CPU cores
    python benchmarks/bench.py --out bench.json

Measures, in one process and on the same model:
  (a) raw `mujoco.mj_step` steps/s on the env's own model (layout 0, `env.unwrapped.model/data`),
      one Python call per physics step (and, for reference, `nstep=frame_skip` per call as the
      env does);
  (b) `PointMazeEnv.step` steps/s with uniform random actions (reset on termination), bare and
      through `gym.make` (TimeLimit, order and passive checkers);
  (c) the ratio (env steps/s * frame_skip) / (mj_step/s): the share of the env's time spent in
      physics (1 = no overhead); (a) and (b) are interleaved in rounds and each figure is its
      best round, so that load from other jobs on the machine skews them alike;
  (d) the time to collect with the optimal expert (`collect_data.collect`, 1 rollout per
      setting-1 pair: 300 episodes), also per 1k transitions;
  (e) the time of one three-setting evaluation of the optimal expert (`common.evaluate_settings`,
      10 episodes per layout: 360 episodes);
  (f) gradient steps/s of the networks of `bc.py --arch mlp` (common.GaussianMLP) and
      `bc.py --arch vrn` (common.BCVRN), Adam, batch 256, the batch built as bc.py builds it
      (features gathered, z^I computed per batch) from the dataset when it exists, else random
      tensors; and, when td3_bc.py is present, one TD3+BC iteration with its networks
      (td3_bc.Critic, common.DeterministicMLP) and default Args. The training steps run on
      `--torch-threads` threads (1 by default: steadier on a shared machine);
  (g) train_collector.py with its default Args, both levels learning from the start: env steps/s
      and gradient updates/s (SAC + DQN) over `--collector-steps` lockstep steps, and the same
      loop with no updates (the acting and storing alone), as the baseline of the ratio.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from typing import ClassVar

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import collect_data  # noqa: E402
import common  # noqa: E402
import env_pointmaze  # noqa: E402


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"seconds": common.POSITIVE, "rounds": common.AT_LEAST_1,
                              "train_steps": common.AT_LEAST_1,
                              "collector_steps": common.AT_LEAST_1,
                              "torch_threads": common.NON_NEGATIVE,
                              "batch_size": common.AT_LEAST_1, "seed": common.NON_NEGATIVE}
    seconds: float = 0.4
    """wall time of each throughput measurement (a, b) in each round"""
    rounds: int = 8
    """rounds of the interleaved measurements (a, b); each figure is its best round"""
    dataset: str = os.path.join(ROOT, "optimal.npz")
    """dataset whose batches feed the training steps (random tensors when it does not exist)"""
    train_steps: int = 300
    """gradient steps timed per network (after 10 warm-up steps)"""
    collector_steps: int = 200
    """lockstep steps of train_collector.py's loop timed in (g), with and without updates"""
    torch_threads: int = 1
    """torch threads of the training steps (0: torch's default); 1 is steadier on a shared box"""
    batch_size: int = 256
    """batch of the training steps"""
    seed: int = 0
    """seed of the random actions, the collection and the evaluation"""
    skip_collect: bool = False
    """skip (d) and (e), the collection and evaluation timings"""
    out: str | None = None
    """also write the figures as JSON to this path"""


def _timed_loop(step, seconds: float, chunk: int) -> tuple[int, float, float]:
    """Call `step(chunk)` until `seconds` of wall time have passed; (inner steps, wall seconds,
    CPU seconds of this thread). CPU time leaves out the time other jobs hold the cores."""
    count, start, cpu_start = 0, time.perf_counter(), time.thread_time()
    while True:
        step(chunk)
        count += chunk
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return count, elapsed, time.thread_time() - cpu_start


def _mj_step_loops(seed: int):
    """(1 mj_step per call, nstep=frame_skip per call) loops on the env's own model, layout 0."""
    env = gym.make("PointMazeNav-v0").unwrapped
    env.reset(seed=seed, options={"layout": 0, "start": (1, 1), "goal": (23, 23)})
    model, data, skip = env.model, env.data, env.frame_skip
    data.ctrl[:] = np.random.default_rng(seed).uniform(-1, 1, size=2)

    def single(n):
        for _ in range(n):
            mujoco.mj_step(model, data)

    def batched(n):
        for _ in range(n // skip):
            mujoco.mj_step(model, data, nstep=skip)

    return single, batched, skip, int(model.ngeom)


def _env_loop(seed: int, wrapped: bool):
    """`env.step` with uniform random actions, reset on termination (or the time limit)."""
    env = gym.make("PointMazeNav-v0") if wrapped else env_pointmaze.PointMazeEnv()
    env.reset(seed=seed, options={"layout": 0, "start": (1, 1), "goal": (23, 23)})
    actions = np.random.default_rng(seed).uniform(-1, 1, size=(4096, 2)).astype(np.float32)
    state = {"t": 0}

    def steps(n):
        for _ in range(n):
            _, _, terminated, truncated, _ = env.step(actions[state["t"] % len(actions)])
            state["t"] += 1
            if terminated or truncated:
                env.reset()

    return steps


def bench_throughput(seconds: float, rounds: int, seed: int) -> dict:
    """(a), (b), (c): the four loops interleaved over `rounds` rounds of `seconds` each, so that
    a neighbour's load hits them alike. Each figure is the best round, in steps per second of
    wall time and per second of this thread's CPU time; the ratio is formed on CPU time (steady
    on a shared machine), its wall-time value and the median of the per-round ratios beside."""
    single, batched, skip, ngeom = _mj_step_loops(seed)
    loops = {"mj_step": (single, 5000), "mj_step_nstep": (batched, 5000),
             "env": (_env_loop(seed, False), 500), "gym_make_env": (_env_loop(seed, True), 500)}
    wall: dict = {name: [] for name in loops}
    cpu: dict = {name: [] for name in loops}
    for loop, chunk in loops.values():  # warm-up
        loop(chunk // 5)
    for _ in range(rounds):
        for name, (loop, chunk) in loops.items():
            count, elapsed, cpu_elapsed = _timed_loop(loop, seconds, chunk)
            wall[name].append(count / elapsed)
            cpu[name].append(count / max(cpu_elapsed, 1e-9))
    best_wall = {name: max(values) for name, values in wall.items()}
    best = {name: max(values) for name, values in cpu.items()}
    per_round = [e * skip / m for e, m in zip(cpu["env"], cpu["mj_step"])]
    result = {"frame_skip": skip, "ngeom": ngeom, "rounds": rounds, "seconds_per_round": seconds}
    for name, key in (("mj_step", "mj_step_per_s"), ("mj_step_nstep", "mj_step_nstep_per_s"),
                      ("env", "env_steps_per_s"), ("gym_make_env", "gym_make_env_steps_per_s")):
        result[key] = best[name]  # per CPU second
        result[f"{key}_wall"] = best_wall[name]
    result.update(
        ratio=best["env"] * skip / best["mj_step"],
        ratio_vs_nstep=best["env"] * skip / best["mj_step_nstep"],
        ratio_wall=best_wall["env"] * skip / best_wall["mj_step"],
        ratio_median_of_rounds=float(np.median(per_round)), ratio_rounds=per_round)
    return result


def bench_collect(seed: int) -> dict:
    start = time.perf_counter()
    data = collect_data.collect(collect_data.Args(rollouts_per_pair=1, seed=seed,
                                                  collector="scripted"))
    seconds = time.perf_counter() - start
    transitions = len(data["actions"])
    return {"collect_episodes": len(data["layout_ids"]), "collect_transitions": transitions,
            "collect_s": seconds, "collect_s_per_1k_transitions": 1000 * seconds / transitions,
            "collect_success_rate": float(data["terminals"].sum() / len(data["layout_ids"]))}


def bench_evaluate(seed: int) -> dict:
    start = time.perf_counter()
    results = common.evaluate_settings(collect_data.expert("optimal", seed), 10, seed)
    seconds = time.perf_counter() - start
    episodes = sum(len(r["successes"]) for r in results.values())
    steps = sum(sum(r["lengths"]) for r in results.values())
    return {"evaluate_episodes": episodes, "evaluate_env_steps": steps, "evaluate_s": seconds,
            "evaluate_success_rates": {s: r["success_rate"] for s, r in results.items()}}


def _batches(args: Args):
    """index -> (features, next_features, z or None, actions, rewards, not_dones), built as the
    training scripts build their batches (features precomputed, z^I computed per batch)."""
    if os.path.isfile(args.dataset):
        data = common.load_dataset(args.dataset)
        maps = common.dataset_maps(data)
        observations, episodes = data["observations"], data["episode_ids"]
        features = torch.as_tensor(common.ll_features(observations, data["goals"], maps, episodes))
        next_features = torch.as_tensor(common.ll_features(data["next_observations"], data["goals"],
                                                           maps, episodes))
        actions, rewards = torch.as_tensor(data["actions"]), torch.as_tensor(data["rewards"])
        not_dones = torch.as_tensor(1.0 - data["terminals"].astype(np.float32))

        def batch(index, need_z):
            z = (torch.as_tensor(common.vrn_input(observations[index], maps, episodes[index]))
                 if need_z else None)
            index = torch.as_tensor(index)
            return (features[index], next_features[index], z, actions[index], rewards[index],
                    not_dones[index])

        return batch, len(actions), f"{os.path.basename(args.dataset)} ({len(actions)} transitions)"
    generator = torch.Generator().manual_seed(args.seed)
    n = 100_000
    features = torch.randn(n, common.FEATURE_DIM, generator=generator)
    next_features = torch.randn(n, common.FEATURE_DIM, generator=generator)
    z = torch.randn(n, 6, common.CROP, common.CROP, generator=generator)
    actions = torch.rand(n, 2, generator=generator) * 2 - 1
    rewards, not_dones = -torch.ones(n), torch.ones(n)

    def batch(index, need_z):
        index = torch.as_tensor(index)
        return (features[index], next_features[index], z[index] if need_z else None,
                actions[index], rewards[index], not_dones[index])

    return batch, n, "random tensors (no dataset found)"


def _bc_step(make, batch):
    """One bc.py gradient step: Gaussian max likelihood with Adam."""
    net = make()
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-4)

    def step(index):
        features, _, z, actions, _, _ = batch(index, net.uses_vrn_input)
        loss = -net.log_prob(actions, features, z).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return step


def _td3_bc_step(batch):
    """One td3_bc.py iteration: `td3_bc.TD3BC.update` with its default Args (a clipped
    double-Q critic update, every `policy_delay`-th iteration the actor and targets)."""
    import td3_bc

    agent = td3_bc.TD3BC(td3_bc.Args(), torch.zeros(common.FEATURE_DIM),
                         torch.ones(common.FEATURE_DIM))
    count = {"iteration": 0}
    keys = ("features", "next_features", "z", "actions", "rewards", "not_dones")

    def step(index):
        count["iteration"] += 1
        agent.update(dict(zip(keys, batch(index, False))), count["iteration"])

    return step


def bench_train(args: Args) -> dict:
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    torch.manual_seed(args.seed)
    batch, n, source = _batches(args)
    rng = np.random.default_rng(args.seed)
    result = {"train_source": source, "torch_threads": torch.get_num_threads()}
    steps = {"bc_mlp": lambda: _bc_step(common.GaussianMLP, batch),
             "bc_vrn": lambda: _bc_step(common.BCVRN, batch)}
    if os.path.isfile(os.path.join(ROOT, "td3_bc.py")):
        steps["td3_bc"] = lambda: _td3_bc_step(batch)
    for name in ("bc_mlp", "bc_vrn", "td3_bc"):
        result[f"{name}_it_per_s"] = None
        if name not in steps:
            continue
        try:
            step = steps[name]()
            for _ in range(10):  # warm-up
                step(rng.integers(n, size=args.batch_size))
            start = time.perf_counter()
            for _ in range(args.train_steps):
                step(rng.integers(n, size=args.batch_size))
            result[f"{name}_it_per_s"] = args.train_steps / (time.perf_counter() - start)
        except Exception as error:  # a script changed under us: report, keep the other figures
            print(f"{name}: failed ({type(error).__name__}: {error})")
    return result


def bench_collector(args: Args) -> dict:
    import train_collector
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    collector_args = train_collector.Args(seed=args.seed, hl_learning_starts=0,
                                          ll_learning_starts=0)
    collector = train_collector.Collector(collector_args, torch.device("cpu"))
    collector.start_episodes()
    while collector.hl_replay.size < collector_args.hl_batch_size:  # fill both replays
        collector.step()
    result = {}
    for name, learn in (("collector_act_only", False), ("collector", True)):
        steps, updates = collector.env_steps, collector.ll_gradient_steps + collector.hl_gradient_steps
        start = time.perf_counter()
        for _ in range(args.collector_steps):
            collector.step()
            if learn:
                collector.update()
        seconds = time.perf_counter() - start
        result[f"{name}_env_steps_per_s"] = (collector.env_steps - steps) / seconds
        result[f"{name}_updates_per_s"] = (collector.ll_gradient_steps
                                           + collector.hl_gradient_steps - updates) / seconds
    result["collector_num_envs"] = collector_args.num_envs
    return result


def main(args: Args) -> dict:
    if args.out:
        common.check_writable(args.out, "--out")
    figures: dict = {"python": platform.python_version(), "mujoco": mujoco.__version__,
                     "torch": torch.__version__, "cpus": os.cpu_count()}
    t0 = time.perf_counter()
    print("(a)-(c) mj_step and env steps, interleaved ...", flush=True)
    figures.update(bench_throughput(args.seconds, args.rounds, args.seed))
    skip = figures["frame_skip"]
    if not args.skip_collect:
        print("(d) collect ...", flush=True)
        figures.update(bench_collect(args.seed))
        print("(e) evaluate ...", flush=True)
        figures.update(bench_evaluate(args.seed))
    print("(f) training steps ...", flush=True)
    figures.update(bench_train(args))
    print("(g) train_collector.py ...", flush=True)
    figures.update(bench_collector(args))
    figures["total_s"] = time.perf_counter() - t0

    def per_s(key):
        return f"{figures[key]:>9,.0f} steps/s CPU, {figures[key + '_wall']:>9,.0f} wall"

    rows = [
        ("(a) mj_step, 1 step per call", per_s("mj_step_per_s")),
        (f"    mj_step, nstep={skip} per call", per_s("mj_step_nstep_per_s")),
        ("(b) PointMazeEnv.step (random actions)", per_s("env_steps_per_s")),
        ("    gym.make('PointMazeNav-v0').step", per_s("gym_make_env_steps_per_s")),
        (f"(c) ratio env*{skip} / mj_step", f"{figures['ratio']:.3f} CPU (wall "
         f"{figures['ratio_wall']:.3f}, median of {figures['rounds']} rounds "
         f"{figures['ratio_median_of_rounds']:.3f})"),
        (f"    ratio env*{skip} / mj_step nstep", f"{figures['ratio_vs_nstep']:.3f} CPU"),
    ]
    if not args.skip_collect:
        rows += [
            (f"(d) collect {figures['collect_episodes']} episodes "
             f"({figures['collect_transitions']} transitions)",
             f"{figures['collect_s']:.1f} s, {figures['collect_s_per_1k_transitions']:.3f} s/1k "
             f"transitions, success {figures['collect_success_rate']:.3f}"),
            (f"(e) evaluate_settings, {figures['evaluate_episodes']} episodes "
             f"({figures['evaluate_env_steps']} steps)",
             f"{figures['evaluate_s']:.1f} s, success " + " ".join(
                 f"s{s}={r:.3f}" for s, r in figures["evaluate_success_rates"].items())),
        ]
    present = os.path.isfile(os.path.join(ROOT, "td3_bc.py"))

    def rate(name):
        value = figures[f"{name}_it_per_s"]
        return (f"{value:.1f} it/s" if value is not None
                else "not present" if name == "td3_bc" and not present else "failed")

    rows += [
        (f"(f) bc.py --arch mlp (GaussianMLP, batch {args.batch_size})", rate("bc_mlp")),
        (f"    bc.py --arch vrn (BCVRN, batch {args.batch_size})", rate("bc_vrn")),
        (f"    td3_bc.py (actor + twin critic, batch {args.batch_size})", rate("td3_bc")),
        ("    batches from", f"{figures['train_source']}, {figures['torch_threads']} torch threads"),
        (f"(g) train_collector.py, {figures['collector_num_envs']} envs, SAC + DQN updates",
         f"{figures['collector_env_steps_per_s']:.0f} env steps/s, "
         f"{figures['collector_updates_per_s']:.1f} updates/s"),
        ("    the same loop without updates",
         f"{figures['collector_act_only_env_steps_per_s']:.0f} env steps/s (ratio "
         f"{figures['collector_env_steps_per_s'] / figures['collector_act_only_env_steps_per_s']:.3f})"),
        ("total", f"{figures['total_s']:.1f} s"),
    ]
    width = max(len(name) for name, _ in rows)
    print(f"\nbenchmark (python {figures['python']}, mujoco {figures['mujoco']}, "
          f"torch {figures['torch']}, {figures['cpus']} CPUs)")
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(figures, f, indent=2)
        print(f"wrote {args.out}")
    return figures


if __name__ == "__main__":
    main(common.cli(Args))
