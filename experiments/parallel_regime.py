"""CNAP in the massively parallel regime: our PPO, CNAP and Brax's own PPO on one GPU (issue 26).

Every agent trains with the `fast` preset (2048 MJX environments x 160 steps per update,
Brax's humanoid settings) on humanoid, ant and halfcheetah: our PPO, CNAP Manual-Gaussian and
CNAP Learned-Gaussian (the learned sampler of Figure 5 that was ahead of PPO on humanoid and
level with it on humanoidstandup, where Learned-Sampling fell far behind), each one run folder of
`python -m cnap_jax.train` with its seeds under one `jax.vmap`, and Brax's own PPO
(`brax.training.agents.ppo.train`, Brax's humanoid settings, one process per seed) at the
same env steps.

  python experiments/parallel_regime.py train --time-limit 540      # on the GPU; repeat to resume
  python experiments/parallel_regime.py report                      # on the CPU (needs rliable)

`train` runs the units in order, one at a time so that every wall-clock is measured alone on
the GPU: per env our PPO, CNAP Manual-Gaussian, the Brax seeds, then CNAP Learned-Gaussian.
Our runs stopped at `--time-limit` resume from their newest checkpoint when the command is
repeated (with their compiled programs in `RUNS_DIR/jax_cache`). A unit that cannot resume (a
Brax run, or one of ours not yet begun) does not start unless its estimated time fits before
the limit; the call then ends sooner, and the unit waits for the next one. The samplers do not train as
lanes of one program (as `mujoco_figures.py` trains them): lanes share one wall-clock, which is what
this comparison measures.

`report` writes `experiments/results/parallel_regime.md` and `parallel_regime.png`: learning
curves against env steps and against training seconds per seed, compilation apart, and the
returns at equal env steps and at equal wall-clock with `cnap_jax.stats`'s intervals.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import struct
import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from cnap_jax.config import ScriptRefusal, preset, run_script
from cnap_jax.failures import check_script_arguments, write_atomically
from cnap_jax.runs.folder import RunFolder
from cnap_jax.runs.provenance import code_version
from cnap_jax.training.checkpoints import has_checkpoint
from cnap_jax.training.chunked import chunk_size
from cnap_jax.training.metrics_log import TENSORBOARD_DIR

EXPERIMENTS = Path(__file__).resolve().parent
RESULTS = EXPERIMENTS / "results"
FAST = preset("humanoid", "fast").ppo
"""The `fast` preset's PPO settings (the same on every MuJoCo env)."""
ENVS = ("humanoid", "ant", "halfcheetah")
"""In the order trained: halfcheetah's MJX solver makes it the slowest per env step."""
AGENTS = ("ppo", "manual_gaussian", "brax", "learned_gaussian")
"""In the order trained: the comparison that matters most (our PPO, CNAP, Brax) first."""
TITLES = {"ppo": "PPO (ours)", "manual_gaussian": "CNAP Manual-Gaussian", "learned_gaussian": "CNAP Learned-Gaussian",
          "brax": "Brax PPO"}
CNAP_AGENTS = ("manual_gaussian", "learned_gaussian")
COLORS = {"ppo": "tab:blue", "manual_gaussian": "tab:red", "learned_gaussian": "tab:orange", "brax": "tab:gray"}
DEFAULT_UPDATES = {"humanoid": 64, "ant": 32, "halfcheetah": 16}
"""Updates of `fast`'s 327,680 env steps per run: humanoid 20,971,520 steps, the others what the GPU budget leaves."""
KNOWN_STEPS_PER_SECOND = {"ppo": 453_000, "manual_gaussian": 293_000, "brax": 189_000}
"""Measured on an H100, humanoid, one seed, 2048 envs x 160 steps (issue 26); Learned-Gaussian's is not known."""
BRAX_SETTINGS = {
    "episode_length": 1000, "action_repeat": 1, "unroll_length": 10, "num_minibatches": 32, "num_updates_per_batch": 8,
    "discounting": 0.97, "reward_scaling": 0.1, "learning_rate": 3e-4, "entropy_cost": 1e-3, "normalize_observations": True,
}
"""Brax's own humanoid PPO settings; num_envs and batch_size follow our rollout (2048 envs, batch 1024)."""
BRAX_EVALS = 16
"""Brax evaluations after its initial one, at most (fewer when they do not divide the updates)."""
BRAX_ALLOWANCE_SECONDS = 150.0
"""A first Brax run's start-up, compilation and evaluations, on top of its training at the known rate."""
OUR_ALLOWANCE_SECONDS = 90.0
"""A new run of ours: start-up, compilation, checkpoints and the final evaluation, on top of its training at the known
one-seed rate (the ninth session's 3-seed humanoid PPO took 167 s on an H200, 99 s of it not training; estimated 229 s)."""
TRAIN_MODULE = [sys.executable, "-m", "cnap_jax.train"]


def load_script(path: Path):
    """A script of this repository as a module, loaded by its path."""
    name = f"{path.parent.name}_{path.stem}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # Its dataclasses look their module up there.
        spec.loader.exec_module(module)
    return sys.modules[name]


MUJOCO = load_script(EXPERIMENTS / "mujoco_figures.py")


@dataclasses.dataclass(frozen=True)
class Args:
    """Train or report the parallel-regime comparison."""

    command: tyro.conf.Positional[Literal["train", "report", "brax"]]
    """train: train (or resume) the runs; report: tables and figure; brax: one Brax PPO run (train starts it)."""
    envs: tuple[str, ...] = ENVS
    """Envs, in the order trained (brax: the first)."""
    agents: tuple[str, ...] = AGENTS
    """Agents (ppo, manual_gaussian, learned_gaussian, brax), in the order trained on each env."""
    seeds: int = 3
    """Seeds per agent: under one jax.vmap for ours, one process each for Brax."""
    total_steps: int | None = None
    """Env steps per seed on every env, rounded down to whole updates; default: DEFAULT_UPDATES."""
    num_envs: int = FAST.num_envs
    """Parallel environments."""
    unroll_length: int = FAST.unroll_length
    """Steps per environment per update (Brax: in unrolls of 10)."""
    eval_episodes: int = 128
    """Episodes per seed of our final evaluation and of each Brax evaluation."""
    checkpoint_every: int = 16
    """Updates between our runs' checkpoints (a 3-seed humanoid checkpoint is about 260 MB)."""
    time_limit: float | None = None
    """Seconds after which the running unit is stopped and no new one starts; our runs resume next time."""
    runs_dir: Path = EXPERIMENTS / "runs" / "parallel"
    """Folder of the run folders, Brax results and logs."""
    results_dir: Path = RESULTS
    """Folder that receives the report and its figure."""
    brax_seed: int = 0
    """brax: the seed."""


def updates_of(args: Args, env: str) -> int:
    batch = args.num_envs * args.unroll_length
    return args.total_steps // batch if args.total_steps is not None else DEFAULT_UPDATES[env]


def brax_result(args: Args, env: str, seed: int) -> Path:
    return args.runs_dir / f"{env}-brax" / f"seed_{seed}.json"


def units(args: Args) -> list[tuple[str, str, int | None]]:
    """(env, agent, Brax seed or None) in training order."""
    return [(env, agent, seed) for env in args.envs for agent in args.agents
            for seed in (range(args.seeds) if agent == "brax" else (None,))]


def unit_name(env: str, agent: str, seed: int | None) -> str:
    return MUJOCO.run_name(env, agent) + ("" if seed is None else f"-seed{seed}")


def unit_done(args: Args, env: str, agent: str, seed: int | None) -> bool:
    """Whether a unit has its result: a Brax seed's JSON, our run's evaluation."""
    if agent == "brax":
        return brax_result(args, env, seed).exists()
    return RunFolder(args.runs_dir / MUJOCO.run_name(env, agent)).is_evaluated()


def unit_command(args: Args, env: str, agent: str, seed: int | None) -> list[str] | None:
    """The command that trains, resumes or (for Brax) runs a unit; None when it is done."""
    if unit_done(args, env, agent, seed):
        return None
    if agent == "brax":
        return [sys.executable, str(Path(__file__).resolve()), "brax", "--envs", env, "--brax-seed", str(seed),
                "--total-steps", str(steps_per_seed(args, env)),
                "--num-envs", str(args.num_envs), "--unroll-length", str(args.unroll_length),
                "--eval-episodes", str(args.eval_episodes), "--runs-dir", str(args.runs_dir)]
    run_dir = args.runs_dir / MUJOCO.run_name(env, agent)
    if has_checkpoint(run_dir):
        return TRAIN_MODULE + ["--resume", str(run_dir)]
    # A run stopped before its first checkpoint has nothing to resume: the CLI starts it anew under its name.
    return TRAIN_MODULE + [
        "--env", env, "--preset", "fast", "--seeds", str(args.seeds),
        "--total-steps", str(steps_per_seed(args, env)),
        "--num-envs", str(args.num_envs), "--unroll-length", str(args.unroll_length),
        "--eval-episodes", str(args.eval_episodes), "--checkpoint-every", str(args.checkpoint_every),
        "--keep-checkpoints", "2", "--out", str(args.runs_dir), "--name", MUJOCO.run_name(env, agent),
    ] + ([] if agent == "ppo" else ["--agent", "cnap", "--sampler", agent])


def train(args: Args) -> None:
    """Trains every unfinished unit in order, one at a time, and records each command with the code's commit."""
    code = code_version()
    args.runs_dir.mkdir(parents=True, exist_ok=True)
    pending, unit_of = [], {}
    for env, agent, seed in units(args):
        command = unit_command(args, env, agent, seed)
        if command is None:
            continue
        name = unit_name(env, agent, seed)
        pending.append((name, command))
        unit_of[name] = (env, agent, seed)
        steps = unit_steps(args, env, seed)
        print(f"queued {name}: {steps:,} env steps, ~{steps / known_rate(agent):.0f} s of training at the H100 humanoid rate",
              flush=True)
        with (args.runs_dir / f"{name}.provenance.jsonl").open("a") as provenance:
            provenance.write(json.dumps({"queued": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                         "command": command, "code": code}) + "\n")
    MUJOCO.exit_if_failed(MUJOCO.run_commands(pending, args.runs_dir, 1, args.time_limit, lambda name: seconds_needed(args, *unit_of[name])))


def known_rate(agent: str) -> float:
    """The agent's known one-seed env steps per second on the H100 (Learned-Gaussian's taken as Manual-Gaussian's)."""
    return KNOWN_STEPS_PER_SECOND.get(agent, KNOWN_STEPS_PER_SECOND["manual_gaussian"])


def steps_per_seed(args: Args, env: str) -> int:
    """Env steps each seed trains on `env`."""
    return updates_of(args, env) * args.num_envs * args.unroll_length


def unit_steps(args: Args, env: str, seed: int | None) -> int:
    """Env steps a unit trains: one Brax seed's, or all seeds' of our run."""
    return steps_per_seed(args, env) * (1 if seed is not None else args.seeds)


def seconds_needed(args: Args, env: str, agent: str, seed: int | None) -> float:
    """A unit's expected wall seconds from its start; 0 for our run that resumes, whose checkpoints keep what it trains."""
    if agent == "brax":
        return brax_seconds_needed(args, env)
    if has_checkpoint(args.runs_dir / MUJOCO.run_name(env, agent)):
        return 0.0
    return unit_steps(args, env, seed) / known_rate(agent) + OUR_ALLOWANCE_SECONDS


def brax_seconds_needed(args: Args, env: str) -> float:
    """A Brax run's expected wall seconds: the longest finished one of this env, else the known rate plus an allowance."""
    finished = [MUJOCO.read_or_exit(path, lambda path=path: json.loads(path.read_text())["seconds"]) for path in (args.runs_dir / f"{env}-brax").glob("seed_*.json")]
    return max(finished) if finished else steps_per_seed(args, env) / known_rate("brax") + BRAX_ALLOWANCE_SECONDS


def train_brax(args: Args) -> None:
    """One seed of Brax's own PPO; writes `ENV-brax/seed_I.json` (each evaluation's return and training seconds) at its end."""
    env = args.envs[0]
    batch = args.num_envs * args.unroll_length
    brax_batch, remainder = divmod(batch, BRAX_SETTINGS["unroll_length"] * BRAX_SETTINGS["num_minibatches"])
    if remainder or brax_batch * BRAX_SETTINGS["num_minibatches"] % args.num_envs:
        raise ScriptRefusal(f"num_envs x unroll_length ({batch}) must split into Brax's 32 minibatches of unrolls of 10 "
                            "over whole rollouts of every env.")
    updates = updates_of(args, env)
    evals = max(d for d in range(1, BRAX_EVALS + 1) if updates % d == 0)
    load_script(EXPERIMENTS.parent / "benchmarks" / "throughput.py").restore_device_put_replicated()
    import brax
    import jax
    from brax import envs as brax_envs
    from brax.training.agents.ppo import train as brax_ppo

    started = time.perf_counter()
    points = []

    def progress(step: int, metrics: dict) -> None:
        points.append({"step": int(step), "return": float(metrics["eval/episode_reward"]),
                       "return_std": float(metrics["eval/episode_reward_std"]),
                       "training_seconds": float(metrics.get("training/walltime", 0.0)),
                       "process_seconds": time.perf_counter() - started})
        print(json.dumps(points[-1]), flush=True)

    brax_ppo.train(
        environment=brax_envs.get_environment(env, backend="mjx"), num_timesteps=updates * batch, num_envs=args.num_envs,
        batch_size=brax_batch, num_evals=evals + 1, num_eval_envs=args.eval_episodes, seed=args.brax_seed,
        progress_fn=progress, **BRAX_SETTINGS,
    )
    path = brax_result(args, env, args.brax_seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "env": env, "seed": args.brax_seed, "settings": {**BRAX_SETTINGS, "num_envs": args.num_envs, "batch_size": brax_batch,
                                                          "num_timesteps": updates * batch, "num_evals": evals + 1,
                                                          "num_eval_envs": args.eval_episodes},
        "evals": points, "seconds": time.perf_counter() - started, "device": jax.devices()[0].device_kind,
        "jax": jax.__version__, "brax": brax.__version__, "command": " ".join([sys.executable, *sys.argv]),
        "code": code_version(),
    }
    write_atomically(path, json.dumps(result, indent=1))


def read_scalars(events_dir: Path, tag: str) -> list[tuple[float, list[tuple[int, float, float]]]]:
    """Per TensorBoard events file of a folder, in the order written: its first event's wall time and `tag`'s (step, wall time, value)."""
    from tensorboardX.proto import event_pb2

    files = []
    for path in sorted(events_dir.glob("events.out.tfevents.*")):
        data, offset, start, points = path.read_bytes(), 0, math.nan, []
        # TFRecord framing: length (8 bytes), its CRC (4), the event, its CRC (4).
        while offset + 12 <= len(data):
            (length,) = struct.unpack_from("<Q", data, offset)
            if offset + 16 + length > len(data):
                break  # The last record of a process killed while writing it.
            event = event_pb2.Event.FromString(data[offset + 12:offset + 12 + length])
            offset += 16 + length
            start = event.wall_time if math.isnan(start) else start
            points += [(event.step, event.wall_time, value.simple_value) for value in event.summary.value if value.tag == tag]
        files.append((start, points))
    return files


def training_timeline(run_dir: Path, num_updates: int, batch_size: int, checkpoint_every: int) -> tuple[dict[int, float], list[float]]:
    """A run's training seconds after each update, compilation excluded, and each process's compilation seconds.

    Each training process writes one events file; its first event is written before the
    train state is built, each update's when its chunk of updates ends. A process's
    compilation is the time from that first event to the end of its first chunk, less one
    chunk at the process's steady rate (from its later chunks): compiling the init and the
    chunk programs (or reading them from the cache), building the train state and, for a new
    run, checkpointing it. Updates that a later process trained again (after resuming from an
    earlier checkpoint) count once, from the later process.
    """
    segments = []
    for start, points in read_scalars(run_dir / TENSORBOARD_DIR / "seed_0", "train/env_steps"):
        walls = {int(step) // batch_size: wall for step, wall, _ in points}
        if not walls:
            continue
        first = min(walls)
        first_chunk_end = first + chunk_size(num_updates, checkpoint_every, first - 1) - 1
        last = max(walls)
        rate = (walls[last] - walls[first_chunk_end]) / (last - first_chunk_end) if last > first_chunk_end else math.nan
        segments.append((start, walls, first, first_chunk_end, rate))
    fallback = float(np.nanmedian([rate for *_, rate in segments])) if any(np.isfinite(s[-1]) for s in segments) else math.nan
    seconds: dict[int, float] = {}
    compile_seconds = []
    for start, walls, first, first_chunk_end, rate in segments:
        rate = rate if np.isfinite(rate) else fallback
        first_chunk = (first_chunk_end - first + 1) * rate
        compile_seconds.append(walls[first_chunk_end] - start - first_chunk)
        offset = seconds.get(first - 1, 0.0)
        for update in [update for update in seconds if update >= first]:
            del seconds[update]
        seconds.update({update: offset + first_chunk + wall - walls[first_chunk_end] for update, wall in walls.items()})
    return seconds, compile_seconds


@dataclasses.dataclass(frozen=True)
class Series:
    """One agent's seeds on one env: returns against env steps and against training seconds per seed."""

    steps: np.ndarray
    """`[U]` env steps per seed at each point."""
    seconds: np.ndarray
    """`[S, U]` training seconds per seed at each point, compilation excluded (ours: the run's over its seeds)."""
    returns: np.ndarray
    """`[S, U]` per seed: ours the mean training episode return of the update, Brax the evaluation return."""
    final_evaluation: np.ndarray
    """`[S]` mean return of the last evaluation (sampled policy); empty while unfinished."""
    compile_seconds: list[float]
    """Compilation of each process (ours: see training_timeline; Brax: first epoch less a steady one)."""
    wall_seconds: float
    """Every process's wall time, start-up, compilation, checkpoints and evaluation included."""
    card: str
    """The devices it trained on."""
    jax: str
    """The jax versions it trained with."""
    code: str
    """The commits of the code (`+changes`: with uncommitted changes)."""
    commands: list[str]
    """The commands that trained it."""


def last_scalar(events_dir: Path, tag: str) -> float:
    """The value `tag` was last logged with in a TensorBoard folder (NaN: never)."""
    points = [point for _, file_points in read_scalars(events_dir, tag) for point in file_points]
    return points[-1][2] if points else math.nan


def provenance_of(runs_dir: Path, name: str) -> tuple[str, list[str]]:
    """The codes and the distinct commands queued for a unit."""
    path = runs_dir / f"{name}.provenance.jsonl"
    lines = MUJOCO.read_or_exit(path, lambda: [json.loads(line) for line in path.read_text().splitlines()]) if path.exists() else []
    return (" + ".join(dict.fromkeys(line["code"] for line in lines)) or "n/a",
            list(dict.fromkeys(" ".join(line["command"]) for line in lines)))


def our_series(args: Args, env: str, agent: str) -> Series | None:
    """An agent's run folder as a Series; None before its first logged update."""
    run_dir = args.runs_dir / MUJOCO.run_name(env, agent)
    folder = RunFolder(run_dir)
    if not folder.metrics_path.exists():
        return None
    metrics = MUJOCO.read_or_exit(folder.metrics_path, folder.read_metrics)
    if not metrics["update"].size:
        return None
    config = MUJOCO.read_or_exit(folder.config_path, folder.read_config)
    code, commands = provenance_of(args.runs_dir, MUJOCO.run_name(env, agent))
    fresh = next((command.split() for command in commands if "--checkpoint-every" in command), None)
    every = int(fresh[fresh.index("--checkpoint-every") + 1]) if fresh else args.checkpoint_every
    timeline, compile_seconds = training_timeline(run_dir, config.ppo.num_updates, config.ppo.batch_size, every)
    seconds = np.array([timeline.get(int(update), math.nan) for update in metrics["update"]]) / config.num_seeds
    evaluation = MUJOCO.read_or_exit(folder.eval_path, folder.read_eval)
    final = np.array([last_scalar(run_dir / TENSORBOARD_DIR / f"seed_{seed}", "eval/sampled_return")
                      for seed in range(config.num_seeds)] if evaluation else [])
    processes = MUJOCO.read_or_exit(folder.processes_path, folder.read_processes)
    return Series(
        steps=metrics["train/env_steps"][0], seconds=np.broadcast_to(seconds, metrics["train/episode_return"].shape),
        returns=metrics["train/episode_return"], final_evaluation=final,
        compile_seconds=compile_seconds,
        wall_seconds=MUJOCO.wall_seconds(args.runs_dir, MUJOCO.run_name(env, agent)),
        card=MUJOCO.card_of_run(folder, evaluation), jax=" + ".join(dict.fromkeys(p["jax"] for p in processes)),
        code=code, commands=commands,
    )


def brax_series(args: Args, env: str) -> Series | None:
    """The finished Brax seeds of an env as a Series (each seed's own seconds); None if none finished."""
    results = [MUJOCO.read_or_exit(path, lambda path=path: json.loads(path.read_text())) for path in sorted((args.runs_dir / f"{env}-brax").glob("seed_*.json"))]
    if not results:
        return None
    steps = np.array([point["step"] for point in results[0]["evals"]])
    seconds, compile_seconds = [], []
    for result in results:
        walls = np.array([point["training_seconds"] for point in result["evals"]])
        epochs = np.diff(walls)
        # Its first training epoch compiles the training program; the evaluations are outside `training/walltime`.
        compiled = epochs[0] - np.median(epochs[1:]) if epochs.size > 1 else math.nan
        compile_seconds.append(float(compiled))
        seconds.append(np.where(steps > 0, walls - compiled, 0.0))
    return Series(
        steps=steps, seconds=np.array(seconds), returns=np.array([[p["return"] for p in r["evals"]] for r in results]),
        final_evaluation=np.array([r["evals"][-1]["return"] for r in results]), compile_seconds=compile_seconds,
        wall_seconds=sum(r["seconds"] for r in results),
        card=" + ".join(dict.fromkeys(r["device"] for r in results)), jax=" + ".join(dict.fromkeys(r["jax"] for r in results)),
        code=" + ".join(dict.fromkeys(r["code"] for r in results)), commands=[r["command"] for r in results],
    )


def score_up_to(series: Series, within: np.ndarray) -> np.ndarray:
    """`[S]` per seed, the mean return over the last 10% of its points where `within [S, U]` (NaN: none)."""
    return np.array([MUJOCO.final_return(series.returns[seed:seed + 1, within[seed]])[0] if within[seed].any() else math.nan
                     for seed in range(series.returns.shape[0])])


def measurable(*scores: np.ndarray | None) -> bool:
    """Whether every set of per-seed scores is there, finite, with at least the two seeds an interval needs."""
    return all(s is not None and s.size >= 2 and np.isfinite(s).all() for s in scores)


def interval_cells(scores: np.ndarray) -> list[str]:
    """The mean and the IQM over seeds with their intervals (n/a: not measurable)."""
    from cnap_jax import stats

    return [stats.mean(scores).text(1), stats.iqm(scores).text(1)] if measurable(scores) else ["n/a", "n/a"]


def improvement(scores: np.ndarray, baseline: np.ndarray | None):
    """P(scores > baseline), a `cnap_jax.stats.Estimate`; None where either is not measurable."""
    from cnap_jax import stats

    return stats.probability_of_improvement(scores, baseline) if measurable(scores, baseline) else None


def improvement_cell(estimate) -> str:
    return "n/a" if estimate is None else estimate.text(2)


def verdict(estimate) -> str:
    """'ahead', 'behind' or 'not separable': where the interval of P(CNAP > PPO) lies against 0.5."""
    if estimate is None:
        return "not measured"
    word = "ahead" if estimate.low > 0.5 else "behind" if estimate.high < 0.5 else "not separable"
    return f"{word} (P = {estimate.text(2)})"


def runs_table(found: dict[tuple[str, str], Series]) -> list[str]:
    """The report's lines on each agent's runs: sizes, compilation, speed, wall time, final evaluation, provenance."""
    lines = [
        "## Runs", "",
        "| env | agent | seeds | env steps per seed | compile s (per process) | training s per seed | env steps/s of a program "
        "| wall s (all processes) | final evaluation, mean +- std over seeds | card | jax | code |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (env, agent), series in found.items():
        last, final = np.nanmax(series.seconds[:, -1]), series.final_evaluation
        lines.append(
            f"| {env} | {TITLES[agent]} | {series.returns.shape[0]} | {int(series.steps[-1]):,} | "
            f"{', '.join(f'{value:.0f}' for value in series.compile_seconds)} | {last:.1f} | {series.steps[-1] / last:,.0f} | "
            f"{series.wall_seconds:.0f} | {f'{final.mean():.1f} +- {final.std():.1f}' if final.size else 'unfinished'} | "
            f"{series.card} | {series.jax} | {series.code} |")
    return lines + ["", "Commands:", ""] + [f"- {env} {TITLES[agent]}: `{command}`" for (env, agent), series in found.items()
                                            for command in series.commands]


def comparison_tables(env: str, present: dict[str, Series], eval_episodes: int) -> tuple[list[str], list[str]]:
    """An env's tables at equal env steps, at equal wall-clock and of the final evaluation, and one reading per CNAP agent and point."""
    equal_steps = min(int(series.steps[-1]) for series in present.values())
    equal_seconds = float(np.nanmin([np.nanmax(series.seconds[:, -1]) for series in present.values()]))
    cards = sorted({series.card for series in present.values()})
    clock_note = [f"The runs trained on different cards ({'; '.join(cards)}): their seconds do not compare.", ""]
    lines, readings = [], []
    for label, within, note in (
        (f"at {equal_steps:,} env steps", lambda s: np.broadcast_to(s.steps <= equal_steps, s.returns.shape), []),
        (f"at {equal_seconds:.1f} training seconds per seed", lambda s: s.seconds <= equal_seconds,
         clock_note if len(cards) > 1 else []),
    ):
        lines += ["", f"## {env}, {label}", ""] + note
        lines += ["| agent | measure | mean [95% CI] | IQM [95% CI] | P(agent > PPO) [95% CI] |", "|---|---|---|---|---|"]
        scores = {agent: score_up_to(series, within(series)) for agent, series in present.items()}
        for agent, agent_scores in scores.items():
            measure = "evaluation return" if agent == "brax" else "training return"
            estimate = improvement(agent_scores, scores.get("ppo")) if agent in CNAP_AGENTS else None
            lines.append(f"| {TITLES[agent]} | {measure} | " + " | ".join(
                interval_cells(agent_scores) + [improvement_cell(estimate) if agent in CNAP_AGENTS else "—"]) + " |")
            if agent in CNAP_AGENTS:
                readings.append(f"{env}, {TITLES[agent]} against our PPO {label}: {verdict(estimate)}.")
    finals = {agent: series.final_evaluation for agent, series in present.items() if series.final_evaluation.size}
    lines += ["", f"## {env}, final evaluation (sampled policy, {eval_episodes} episodes per seed)", "",
              "| agent | mean [95% CI] | IQM [95% CI] | P(agent > PPO) [95% CI] | P(agent > Brax PPO) [95% CI] |",
              "|---|---|---|---|---|"]
    for agent, final in finals.items():
        against = [improvement_cell(improvement(final, finals.get(other))) if other != agent else "—" for other in ("ppo", "brax")]
        lines.append(f"| {TITLES[agent]} | " + " | ".join(interval_cells(final) + against) + " |")
    return lines, readings


def shown_path(path: Path) -> str:
    """`path` relative to the repository when it lies inside it, so that the report names no machine's folders."""
    repository = EXPERIMENTS.parent
    resolved = path.resolve()
    return str(resolved.relative_to(repository)) if resolved.is_relative_to(repository) else str(path)


def report(args: Args) -> None:
    """Writes the report and its figure from the run folders and Brax results that exist; nothing without one."""
    found = {}
    for env in args.envs:
        for agent in args.agents:
            series = brax_series(args, env) if agent == "brax" else our_series(args, env, agent)
            if series is not None:
                found[env, agent] = series
    if not found:
        raise ScriptRefusal(f"{args.runs_dir} holds no run or Brax result of the selected envs and agents; nothing was written.")
    lines = [
        "# CNAP in the massively parallel regime: ours and Brax's PPO on one GPU", "",
        f"Runs from `{shown_path(args.runs_dir)}`. Our agents: the `fast` preset ({args.num_envs} envs x {args.unroll_length} steps per "
        "update), all seeds of an agent in one program (`jax.vmap`). Brax PPO: `brax.training.agents.ppo.train` with Brax's "
        "humanoid settings (batch 1024, unrolls of 10, 32 minibatches, 8 updates per batch, γ 0.97, reward scaling 0.1, "
        "lr 3e-4, entropy 1e-3, observation normalization, its default networks), one process per seed.", "",
        "Measures. Ours: per update, the mean return of the training episodes that ended in its rollout (sampled policy, "
        "parameters changing across an episode). Brax: the return of its evaluations (sampled policy, "
        f"{args.eval_episodes} episodes of fixed parameters). A score at a point is a seed's mean over the last 10% of its "
        "points up to it (Brax: its last evaluation). Final evaluation: our runs' evaluation after training and Brax's last "
        "evaluation, the same measure for all four agents.", "",
        "Wall-clock. Training seconds per seed, compilation excluded: ours are the seconds of the run (its seeds share one "
        "program) divided by its seeds, from the end time of every chunk of updates in the run's TensorBoard events "
        "(checkpoints included, every "
        f"{args.checkpoint_every} updates); Brax's are its `training/walltime` (evaluations excluded). Compilation is measured "
        "as the first chunk's time less the steady time of a chunk: ours from the process's first event to the end of its "
        "first chunk (init and chunk programs compiled or read from the cache, the train state built and, for a new run, "
        "checkpointed), Brax's first training epoch less its median epoch. Wall s: ours every process of the run (start-up, "
        "compilation, training, checkpoints, evaluation), Brax each seed's `train` call (its evaluations included). "
        "Intervals: 95% stratified bootstrap (`cnap_jax.stats`, rliable) over seeds; P(X > PPO) is the probability that a "
        "seed of X beats a seed of our PPO.", "",
    ] + runs_table(found)
    readings = []
    for env in args.envs:
        present = {agent: series for (run_env, agent), series in found.items() if run_env == env}
        if present:
            tables, env_readings = comparison_tables(env, present, args.eval_episodes)
            lines += tables
            readings += env_readings
    missing = [unit_name(env, agent, seed) for env, agent, seed in units(args) if not unit_done(args, env, agent, seed)]
    lines += ["", "## Reading (generated from the intervals above)", ""]
    lines += [f"- {reading}" for reading in readings] or ["- No CNAP run beside a PPO run yet."]
    lines += ["", "Ahead / behind: the interval of P(CNAP > PPO) lies above / below 0.5; not separable: it holds 0.5.",
              f"Not finished or not run: {', '.join(missing) if missing else 'none'}."]
    args.results_dir.mkdir(parents=True, exist_ok=True)
    write_atomically(args.results_dir / "parallel_regime.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    draw(found, args.results_dir / "parallel_regime.png")


def draw(found: dict[tuple[str, str], Series], path: Path) -> None:
    """A row per env: returns against env steps and against training seconds per seed (legend: the first process's compilation)."""
    from matplotlib.figure import Figure

    from cnap_jax.runs.curves import draw_curve

    envs = list(dict.fromkeys(env for env, _ in found))
    if not envs:
        return
    figure = Figure(figsize=(11, 3.6 * len(envs)))
    axes = figure.subplots(len(envs), 2, squeeze=False)
    for row, env in enumerate(envs):
        for (run_env, agent), series in found.items():
            if run_env != env:
                continue
            # The first process's: later ones read their programs from the compilation cache.
            compiled = series.compile_seconds[0] if series.compile_seconds else math.nan
            draw_curve(axes[row, 0], series.steps, series.returns, TITLES[agent], COLORS[agent])
            # Brax's seeds have their own clocks; a curve needs one, their mean.
            draw_curve(axes[row, 1], np.nanmean(series.seconds, axis=0), series.returns,
                       f"{TITLES[agent]} (compile {compiled:.0f} s)", COLORS[agent])
        for column, label in enumerate(("environment steps per seed", "training seconds per seed (compilation excluded)")):
            axis = axes[row, column]
            axis.set_title(f"{env}", fontsize=10)
            axis.set_xlabel(label, fontsize=8)
            axis.set_ylabel("episode return (Brax: evaluation)", fontsize=8)
            axis.grid(alpha=0.3)
            axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    print(f"wrote {path}")


def main(args: Args) -> None:
    for field, given, known in (("envs", args.envs, ENVS), ("agents", args.agents, AGENTS)):
        if set(given) - set(known):
            raise ScriptRefusal(f"--{field} {sorted(set(given) - set(known))} are not among {', '.join(known)}.")
    check_script_arguments(
        {"--seeds": args.seeds, "--total-steps": args.total_steps, "--num-envs": args.num_envs, "--unroll-length": args.unroll_length,
         "--eval-episodes": args.eval_episodes, "--checkpoint-every": args.checkpoint_every},
        {"--runs-dir": args.runs_dir, "--results-dir": args.results_dir},
    )
    {"train": train, "report": report, "brax": train_brax}[args.command](args)


if __name__ == "__main__":
    run_script(lambda: main(tyro.cli(Args)))
