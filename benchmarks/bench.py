"""Throughput of the maze world, the expert collector, evaluation and the training steps.

    python benchmarks/bench.py                 # about 90 s on 2 CPU cores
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
  (e) the time of one three-setting evaluation (`evaluation.evaluate_settings`, 10 episodes per
      layout: 360 episodes) of the committed optimal collector and of an untrained (failing)
      hierarchical policy, under each protocol (a training run's evaluation runs both);
  (f) the compute bound of every training loop (bc.py --arch mlp / vrn, td3_bc.py, hhim.py,
      horible_stage1.py, horible_stage2.py, hbcq.py, and train_collector.py's SAC and DQN
      updates), one iteration as the script runs it, on the dataset when it exists (else a
      small scripted collection): the FLOPs of one iteration (torch's flop counter, forward and
      backward), iterations/s, the achieved GFLOP/s and its ratio to a dense float32 matmul of
      the loop's largest shape, measured in the same run on the same threads
      (`--torch-threads`, 1 by default: one thread is what reproduce.py gives each job);
  (g) train_collector.py with its default Args, both levels learning from the start: env steps/s
      and gradient updates/s (SAC + DQN) over `--collector-steps` lockstep steps, and the same
      loop with no updates (the acting and storing alone), as the baseline of the ratio;
  (h) from (e) and (f): the estimated minutes of each job of `reproduce.py --preset paper`
      (its iterations at (f)'s rate, its evaluations between (e)'s two costs), and of the
      preset's seeds on both datasets spread over the machine's cores.
"""

from __future__ import annotations

import copy
import itertools
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from typing import Annotated, ClassVar

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import checkpoints  # noqa: E402
import cli  # noqa: E402
import collect_data  # noqa: E402
import common  # noqa: E402
import dataset_io  # noqa: E402
import env_pointmaze  # noqa: E402
import evaluation  # noqa: E402
import networks  # noqa: E402


@dataclass
class Args:
    RANGES: ClassVar[dict] = {"seconds": cli.POSITIVE, "rounds": cli.AT_LEAST_1,
                              "seconds_per_loop": cli.POSITIVE,
                              "collector_steps": cli.AT_LEAST_1,
                              "torch_threads": cli.NON_NEGATIVE,
                              "batch_size": cli.AT_LEAST_1, "seed": cli.NON_NEGATIVE}
    seconds: float = 0.4
    """wall time of each throughput measurement (a, b) in each round"""
    rounds: int = 8
    """rounds of the interleaved measurements (a, b); each figure is its best round"""
    dataset: str = os.path.join(ROOT, "optimal.npz")
    """dataset whose batches feed the training loops (a small scripted collection when it does
    not exist)"""
    seconds_per_loop: float = 3.0
    """wall time over which each training loop's iterations/s is measured (f)"""
    collector_steps: int = 200
    """lockstep steps of train_collector.py's loop timed in (g), with and without updates"""
    torch_threads: int = 1
    """torch threads of the evaluations and training loops (0: torch's default); 1 is what
    reproduce.py gives each job"""
    batch_size: int = 256
    """batch of the BC, TD3+BC, HHIM and stage-1 loops (stage 2 and HBCQ keep their own)"""
    seed: int = 0
    """seed of the random actions, the collection and the evaluation"""
    skip_collect: bool = False
    """skip (d), (e) and (h): the collection and evaluation timings, and the estimates"""
    out: Annotated[str | None, cli.unset("PATH")] = None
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
    """(e) One three-setting evaluation (10 episodes per layout: 360) of the committed optimal
    collector (an expert with the learners' kinds of network) and of an untrained hierarchical
    policy, which fails nearly always and so runs every episode to the time limit."""
    torch.manual_seed(seed)
    policies = {"expert": checkpoints.load_policy(os.path.join(ROOT, "collectors", "optimal.pt")),
                "failing": evaluation.hierarchical_policy(networks.VRN().eval(),
                                                          networks.GaussianMLP().eval())}
    result = {}
    for name, policy in policies.items():
        for protocol in evaluation.PROTOCOLS:
            start = time.perf_counter()
            outcome = evaluation.evaluate_settings(policy, 10, seed, protocol)
            seconds = time.perf_counter() - start
            steps = sum(sum(r["lengths"]) for r in outcome.values())
            result[f"evaluate_{name}_{protocol}"] = {
                "episodes": sum(len(r["successes"]) for r in outcome.values()), "env_steps": steps,
                "seconds": seconds, "env_steps_per_s": steps / seconds,
                "success_rates": {s: r["success_rate"] for s, r in outcome.items()}}
    return result


# ----------------------------------------------------------------------------------------------
# (f) The compute bound of every training loop
# ----------------------------------------------------------------------------------------------


def _training_data(args: Args) -> tuple[dict, str]:
    """The dataset whose batches feed the loops: --dataset, or a small scripted collection."""
    if os.path.isfile(args.dataset):
        return dataset_io.load_dataset(args.dataset), os.path.basename(args.dataset)
    print(f"    {args.dataset} not found: a scripted collection of 300 episodes stands in")
    data = collect_data.collect(collect_data.Args(rollouts_per_pair=1, seed=args.seed,
                                                  collector="scripted"))
    return data, "a scripted collection (300 episodes)"


def _conv_shape(batch: int) -> tuple[int, int, int]:
    """The matmul of the VRN's widest 3x3 convolution as im2col: (B * 49, 9 C) @ (9 C, C)."""
    c = networks.VRN_CHANNELS
    return batch * common.CROP**2, 9 * c, c


def _loops(args: Args, data: dict, collector) -> dict:
    """name -> (make, matmul shape): `make()` builds the networks and returns `step(rng)`, one
    iteration of the script's loop (batch, losses, backward, optimiser steps); the shape
    (M, K, N) of a dense matmul like the loop's largest, its reference."""
    import hbcq
    import hhim
    import horible_stage1
    import horible_stage2
    import td3_bc

    b = args.batch_size
    maps = common.dataset_maps(data)
    observations, episodes = data["observations"], data["episode_ids"]
    features = common.ll_features(observations, data["goals"], maps, episodes)
    next_features = common.ll_features(data["next_observations"], data["goals"], maps, episodes)
    actions = torch.as_tensor(data["actions"])
    segments = common.hl_dataset(data)
    real_steps = float(segments.lengths.mean())

    def bc(arch):  # bc.py's loop
        def make():
            net = networks.GaussianMLP() if arch == "mlp" else networks.BCVRN()
            optimizer = torch.optim.Adam(net.parameters(), lr=3e-4)

            def step(rng):
                index = rng.integers(len(actions), size=b)
                z = (torch.as_tensor(common.vrn_input(observations[index], maps, episodes[index]))
                     if net.uses_vrn_input else None)
                loss = -net.log_prob(actions[index], torch.as_tensor(features[index]), z).mean()
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            return step
        return make

    def td3():  # td3_bc.py's loop
        tensors = {"features": torch.as_tensor(features),
                   "next_features": torch.as_tensor(next_features), "actions": actions,
                   "rewards": torch.as_tensor(data["rewards"]),
                   "not_dones": torch.as_tensor(1.0 - data["terminals"].astype(np.float32))}
        agent = td3_bc.TD3BC(td3_bc.Args(), torch.as_tensor(features.mean(axis=0)),
                             torch.as_tensor(features.std(axis=0) + 1e-3))
        count = [0]

        def step(rng):
            count[0] += 1
            index = torch.as_tensor(rng.integers(len(features), size=b))
            agent.update({k: v[index] for k, v in tensors.items()}, count[0])
        return step

    def two_level(losses_of):  # hhim.py's and horible_stage1.py's loops
        def make():
            hl, ll = networks.VRN(), networks.GaussianMLP()
            optimizers = [torch.optim.Adam(net.parameters(), lr=3e-4) for net in (hl, ll)]

            def step(rng):
                losses = losses_of(hl, ll, segments, rng.integers(len(segments), size=b))
                for optimizer in optimizers:
                    optimizer.zero_grad()
                (losses[0] + losses[1]).backward()
                for optimizer in optimizers:
                    optimizer.step()
            return step
        return make

    def refinement(script):  # horible_stage2.py's and hbcq.py's loops (their default Args)
        bcq_args = script.Args()

        def make():
            q, omega = networks.VRN(), networks.VRN()
            target = copy.deepcopy(q).requires_grad_(False)
            optimizer = torch.optim.Adam(q.parameters(), lr=bcq_args.learning_rate)
            if script is hbcq:  # the imitation model learns beside Q
                optimizer.add_param_group({"params": list(omega.parameters())})
                labels = torch.as_tensor(segments.labels)
            else:  # stage 2's omega is frozen, its posteriors computed once
                omega.requires_grad_(False)
                posteriors = torch.full((len(segments), common.NUM_OPTIONS),
                                        1.0 / common.NUM_OPTIONS)

            def step(rng):
                index = rng.integers(len(segments), size=bcq_args.batch_size)
                if script is hbcq:
                    td, imitation, _ = hbcq.hbcq_losses(q, target, omega, segments,
                                                        labels[index], index, bcq_args)
                    loss = td + imitation
                else:
                    loss, _ = horible_stage2.td_loss(q, target, omega, segments,
                                                     posteriors[index], index, bcq_args)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                networks.polyak_update(target, q, bcq_args.tau)
            return step
        return make, _conv_shape(bcq_args.batch_size)

    hidden = networks.HIDDEN
    loops = {
        "bc": (bc("mlp"), (b, hidden, hidden)),
        "bc_vrn": (bc("vrn"), _conv_shape(b)),
        "td3_bc": (td3, (b, hidden, hidden)),
        "hhim": (two_level(hhim.hhim_losses), _conv_shape(b)),
        "stage1": (two_level(lambda *a: horible_stage1.em_losses(*a)[:2]),
                   (round(b * real_steps * common.NUM_OPTIONS), hidden, hidden)),
        "stage2": refinement(horible_stage2),
        "hbcq": refinement(hbcq),
    }
    loops.update(_collector_loops(collector))
    return loops


def _collector_loops(collector) -> dict:
    """train_collector.py's SAC update of the LL and its double-DQN update of the HL, on the
    replays of `collector` (_filled_collector)."""
    collector_args = collector.args

    def sac():
        def step(rng):
            collector.sac.update(collector.tensors(collector.ll_replay.sample(
                collector.rng, collector_args.ll_batch_size)))
        return step

    def dqn():
        return lambda rng: collector.update_hl()

    return {"collector_sac": (sac, (collector_args.ll_batch_size, collector_args.ll_hidden,
                                    collector_args.ll_hidden)),
            "collector_dqn": (dqn, _conv_shape(collector_args.hl_batch_size))}


def matmul_gflops(shape: tuple[int, int, int], seconds: float, rounds: int = 3) -> float:
    """GFLOP/s of a dense float32 (M, K) @ (K, N) matmul, the best of `rounds`."""
    m, k, n = shape
    generator = torch.Generator().manual_seed(0)
    a, b = torch.randn(m, k, generator=generator), torch.randn(k, n, generator=generator)
    best = 0.0
    for _ in range(rounds):
        count, elapsed, _ = _timed_loop(lambda c: [a @ b for _ in range(c)], seconds / rounds, 4)
        best = max(best, 2 * m * k * n * count / elapsed / 1e9)
    return best


def bench_compute(args: Args, collector) -> dict:
    """(f) Per loop: the FLOPs of one iteration (torch's flop counter: matmuls and
    convolutions, forward and backward), iterations/s on `--torch-threads` threads, the achieved
    GFLOP/s, and their ratio to a dense float32 matmul of the loop's largest shape measured
    here too; the collector's loops on `collector` (_filled_collector)."""
    from torch.utils.flop_counter import FlopCounterMode
    torch.set_flush_denormal(True)  # as horible_stage1.py
    data, source = _training_data(args)
    result = {"train_source": source, "torch_threads": torch.get_num_threads(), "loops": {}}
    for name, (make, shape) in _loops(args, data, collector).items():
        torch.manual_seed(args.seed)
        rng = np.random.default_rng(args.seed)
        step = make()
        for _ in range(3):  # warm-up
            step(rng)
        with FlopCounterMode(display=False) as counter:
            step(rng)
        count, elapsed, _ = _timed_loop(lambda c: [step(rng) for _ in range(c)],
                                        args.seconds_per_loop, 1)
        flops = counter.get_total_flops()
        reference = matmul_gflops(shape, 1.0)
        achieved = flops * count / elapsed / 1e9
        result["loops"][name] = {"gflop_per_iteration": flops / 1e9,
                                 "iterations_per_s": count / elapsed, "gflop_per_s": achieved,
                                 "matmul_shape": list(shape), "matmul_gflop_per_s": reference,
                                 "ratio": achieved / reference}
        print(f"    {name}: {count / elapsed:.1f} it/s, {achieved:.1f} GFLOP/s", flush=True)
    return result


# (h) reproduce.py's job -> the loop of (f) that it runs
JOB_LOOPS = {"hhim_init": "hhim", "bc": "bc", "bc_vrn": "bc_vrn", "td3_bc": "td3_bc",
             "hhim": "hhim", "stage1": "stage1", "stage1_init": "stage1",
             "horible_vrn": "stage2", "hbcq": "hbcq"}


def paper_estimates(figures: dict, cores: int) -> dict:
    """(h) Minutes of each job of one seed and dataset of `reproduce.py --preset paper`: its
    iterations at the loop's rate of (f), plus its evaluations at (e)'s expert cost (low) and
    failing-policy cost (high), each under both protocols; and the preset's seeds x 2 datasets
    over `cores` workers."""
    import reproduce
    seeds, iterations, evaluations, _ = reproduce.PRESETS["paper"]
    kinds = {"hhim_init": "init", **{name: kind for name, _, kind, _ in reproduce.ROWS.values()}}
    evaluation_s = [sum(figures[f"evaluate_{name}_{protocol}"]["seconds"]
                        for protocol in evaluation.PROTOCOLS) for name in ("expert", "failing")]
    jobs = {}
    for job, loop in JOB_LOOPS.items():
        train_min = iterations[kinds[job]] / figures["loops"][loop]["iterations_per_s"] / 60
        jobs[job] = {"iterations": iterations[kinds[job]], "train_min": train_min,
                     "min_low": train_min + evaluations * evaluation_s[0] / 60,
                     "min_high": train_min + evaluations * evaluation_s[1] / 60}
    runs = seeds * len(reproduce.DATASETS)
    return {"jobs": jobs, "seeds": seeds, "cores": cores,
            "preset_h_low": runs * sum(j["min_low"] for j in jobs.values()) / cores / 60,
            "preset_h_high": runs * sum(j["min_high"] for j in jobs.values()) / cores / 60}


def _filled_collector(args: Args):
    """train_collector.py's Collector with its default Args, both levels learning from the start,
    its replays filled by its own loop."""
    import train_collector
    collector_args = train_collector.Args(seed=args.seed, hl_learning_starts=0,
                                          ll_learning_starts=0)
    collector = train_collector.Collector(collector_args, torch.device("cpu"))
    collector.start_episodes()
    while collector.hl_replay.size < collector_args.hl_batch_size:
        collector.step()
    return collector


def bench_collector(args: Args, collector) -> dict:
    collector_args = collector.args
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
        cli.check_writable(args.out, "--out")
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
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
    print("(f) training loops ...", flush=True)
    collector = _filled_collector(args)  # (f) times its updates, (g) its loop
    figures.update(bench_compute(args, collector))
    print("(g) train_collector.py ...", flush=True)
    figures.update(bench_collector(args, collector))
    if not args.skip_collect:
        figures["paper_estimates"] = paper_estimates(figures, len(os.sched_getaffinity(0)))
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
        ]
        for name, protocol in itertools.product(("expert", "failing"), evaluation.PROTOCOLS):
            e = figures[f"evaluate_{name}_{protocol}"]
            rows.append((f"(e) evaluate_settings, {name}, {protocol}: {e['episodes']} episodes "
                         f"({e['env_steps']} steps)",
                         f"{e['seconds']:.1f} s, {e['env_steps_per_s']:,.0f} env steps/s, "
                         "success " + " ".join(f"s{s}={r:.3f}"
                                               for s, r in e["success_rates"].items())))
    rows += [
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
    print(f"\n(f) training loops on {figures['torch_threads']} thread(s), batches from "
          f"{figures['train_source']}")
    print("| loop | GFLOP / iteration | iterations/s | GFLOP/s | matmul (M, K, N) | its GFLOP/s "
          "| ratio |\n|---|---|---|---|---|---|---|")
    for name, loop in figures["loops"].items():
        print(f"| {name} | {loop['gflop_per_iteration']:.3f} | {loop['iterations_per_s']:.1f} | "
              f"{loop['gflop_per_s']:.1f} | {tuple(loop['matmul_shape'])} | "
              f"{loop['matmul_gflop_per_s']:.1f} | {loop['ratio']:.2f} |")
    if "paper_estimates" in figures:
        estimates = figures["paper_estimates"]
        print("\n(h) reproduce.py --preset paper, estimated: minutes per job (one seed, one "
              "dataset; evaluations at the expert's to the failing policy's cost)")
        print("| job | iterations | training min | with its evaluations, min |\n|---|---|---|---|")
        for job, e in estimates["jobs"].items():
            print(f"| {job} | {e['iterations']} | {e['train_min']:.1f} | "
                  f"{e['min_low']:.1f}-{e['min_high']:.1f} |")
        print(f"{estimates['seeds']} seeds x 2 datasets on {estimates['cores']} cores: "
              f"{estimates['preset_h_low']:.1f}-{estimates['preset_h_high']:.1f} h")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(figures, f, indent=2)
        print(f"wrote {args.out}")
    return figures


if __name__ == "__main__":
    main(cli.parse(Args))
