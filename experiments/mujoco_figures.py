"""MuJoCo figures of the paper (Figures 4 and 5) and the appendix's frames, ours.

Every curve comes from a run folder of `python -m cnap_jax.train` (all seeds of a run in one
`jax.vmap`), so that a run cut short by a device call's time limit resumes from its newest
checkpoint when the command is repeated. An env's four samplers train as lanes of one run,
`ENV-lanes` (4 x --seeds seeds, `--lane-samplers`): one program instead of four processes
time-sharing the GPU (`--no-sampler-lanes` trains one run per sampler). The paper's regime (PPO on 1e6 env steps, 2048
transitions per rollout, 10 epochs x 32 minibatches; N = 11, K = 10, 1 GNN step) is kept,
except that the 2048 transitions come from `--num-envs` parallel environments of
2048 / num-envs steps each instead of one environment's 2048 steps.

  python experiments/mujoco_figures.py train --figures 4          # Swimmer, HalfCheetah: PPO and every sampler
  python experiments/mujoco_figures.py train --envs humanoid --agents ppo manual_gaussian --jobs 2
  python experiments/mujoco_figures.py report                     # tables, curves and CSVs from the run folders
  python experiments/mujoco_figures.py frames                     # 8 frames of PPO and CNAP (Manual-Gaussian)
  python experiments/mujoco_figures.py figure --curves A/mujoco_curves.csv B/mujoco_curves.csv --results-dir C

`report` writes `experiments/results/mujoco.md`, `mujoco_curves.csv` (per seed and update)
and `figure4.png` / `figure5.png`, laid out as the paper's figures: one panel per env and
sampler, CNAP (red) against PPO (blue), and on Swimmer expand-all (green). `figure` draws the
same figures from the `mujoco_curves.csv` of earlier reports, so that runs whose folders are gone
(they are not committed) can be drawn beside new ones; `report` refuses to write over a
`mujoco_curves.csv` that holds such runs' curves, unless given `--replace`.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tyro

from cnap_jax.config import ScriptRefusal, run_script

EXPERIMENTS = Path(__file__).parent
RESULTS = EXPERIMENTS / "results"
FIGURES = {4: ("swimmer", "halfcheetah"), 5: ("humanoid", "humanoidstandup")}
SAMPLERS = ("manual_gaussian", "learned_gaussian", "reuse_policy", "learned_sampling")
"""The four samplers of the paper's Figures 4 and 5 (of `cnap_jax.agents.samplers.SAMPLERS`, which holds others too)."""
SAMPLER_TITLES = {
    "manual_gaussian": "Manual-Gaussian",
    "learned_gaussian": "Learned-Gaussian",
    "reuse_policy": "Reuse-Policy",
    "learned_sampling": "Learned-Sampling",
    "expand_all": "expand-all",
}
ROLLOUT_TRANSITIONS = 2048
"""The paper's transitions per PPO update (one env's 2048-step rollout there)."""


LANES = "lanes"
"""The run of an env's samplers trained side by side (`ENV-lanes`)."""
COMPILATION_CACHE = "jax_cache"
"""The runs' shared folder of compiled programs (JAX's persistent compilation cache), in the runs folder."""


def agents_of(env: str) -> tuple[str, ...]:
    """'ppo' and the samplers of the paper's figure for `env` (Swimmer's 11^2 actions also expand all)."""
    return ("ppo",) + SAMPLERS + (("expand_all",) if env == "swimmer" else ())


@dataclasses.dataclass(frozen=True)
class Args:
    """Train, report or render the MuJoCo experiments."""

    command: tyro.conf.Positional[Literal["train", "report", "figure", "improvement", "frames"]]
    """train: train (or resume) the runs; report: tables, curves and CSVs; figure: the figures from --curves; improvement: P(CNAP > PPO) from --curves; frames: the appendix's frames."""
    figures: tuple[Literal[4, 5], ...] = (4, 5)
    """The paper's figures whose envs are used (4: Swimmer, HalfCheetah; 5: Humanoid, HumanoidStandup)."""
    envs: tuple[str, ...] = ()
    """Only these envs (default: all of --figures)."""
    agents: tuple[str, ...] = ()
    """Only these agents: ppo and sampler names (default: all of each env's figure)."""
    seeds: int = 5
    """Seeds per run, trained at once under jax.vmap."""
    num_envs: int = 32
    """Parallel environments; each takes 2048 / num_envs steps per rollout."""
    total_steps: int = 1_000_000
    """Environment steps per seed."""
    eval_episodes: int = 20
    """Evaluation episodes per seed after training."""
    sampler_lanes: bool = True
    """Train an env's selected samplers (but expand-all, whose K differs) as lanes of one run (for a GPU; on a CPU, one run per sampler is faster)."""
    jobs: int = 1
    """Runs trained at once, each in its own process (on one GPU they share it)."""
    time_limit: float | None = None
    """Seconds after which running runs are stopped (they resume from their last checkpoint next time) and no new one starts."""
    runs_dir: Path = EXPERIMENTS / "runs"
    """Folder of the run folders."""
    results_dir: Path = RESULTS
    """Folder that receives tables, curves and frames."""
    curves: tuple[Path, ...] = ()
    """For `figure` and `improvement`: the `mujoco_curves.csv` files of earlier reports (where two hold an env's agent, the last wins)."""
    replace: bool = False
    """For `report`: write over a `mujoco_curves.csv` that holds curves no run folder under --runs-dir holds (they are then lost)."""


def selected_agents(args: Args) -> list[tuple[str, str]]:
    """(env, agent) pairs, in figure order."""
    envs = [env for figure in args.figures for env in FIGURES[figure]]
    unknown = set(args.envs) - set(envs)
    if unknown:
        raise ScriptRefusal(f"--envs {sorted(unknown)} are not in figures {args.figures} ({', '.join(envs)}).")
    agents = dict.fromkeys(agent for env in envs if not args.envs or env in args.envs for agent in agents_of(env))
    unknown = set(args.agents) - set(agents)
    if unknown:
        raise ScriptRefusal(f"--agents {sorted(unknown)} are not among the selected envs' agents ({', '.join(agents)}).")
    return [(env, agent) for env in envs if not args.envs or env in args.envs for agent in agents_of(env)
            if not args.agents or agent in args.agents]


def lane_samplers(args: Args, env: str) -> tuple[str, ...]:
    """The selected samplers of `env` that train as lanes of `ENV-lanes` (none unless two or more)."""
    samplers = tuple(agent for run_env, agent in selected_agents(args) if run_env == env and agent in SAMPLERS)
    return samplers if args.sampler_lanes and len(samplers) > 1 else ()


def selected_runs(args: Args) -> list[tuple[str, str]]:
    """(env, agent) pairs of the run folders to train, in figure order; `LANES` stands for the lanes run."""
    runs = []
    for env, agent in selected_agents(args):
        if agent not in lane_samplers(args, env):
            runs.append((env, agent))
        elif (env, LANES) not in runs:
            runs.append((env, LANES))
    return runs


def run_name(env: str, agent: str) -> str:
    return f"{env}-{agent}"


def train_command(args: Args, env: str, agent: str) -> list[str] | None:
    """The `cnap_jax.train` command line that starts or resumes a run; None when it is finished."""
    from cnap_jax.runs.folder import RunFolder

    run_dir = args.runs_dir / run_name(env, agent)
    folder = RunFolder(run_dir)
    if agent == LANES and folder.config_path.exists():
        trained = read_or_exit(folder.config_path, folder.read_config).agent.lane_samplers
        if trained != lane_samplers(args, env):
            raise ScriptRefusal(f"{run_dir} trains the samplers {trained}, not {lane_samplers(args, env)}; "
                                "select those, or move the folder away.")
    if folder.is_evaluated():
        return None
    command = [sys.executable, "-m", "cnap_jax.train"]
    if folder.has_checkpoint():
        return command + ["--resume", str(run_dir)]
    # A run stopped before its first checkpoint has nothing to resume: the CLI starts it anew under its name.
    if ROLLOUT_TRANSITIONS % args.num_envs:
        raise ScriptRefusal(f"--num-envs must divide {ROLLOUT_TRANSITIONS}; got {args.num_envs}.")
    command += [
        "--env", env, "--preset", "paper", "--seeds", str(args.seeds), "--total-steps", str(args.total_steps),
        "--num-envs", str(args.num_envs), "--unroll-length", str(ROLLOUT_TRANSITIONS // args.num_envs),
        "--eval-episodes", str(args.eval_episodes), "--out", str(args.runs_dir), "--name", run_name(env, agent),
    ]
    if agent == LANES:
        samplers = lane_samplers(args, env)
        command[command.index("--seeds") + 1] = str(args.seeds * len(samplers))
        command += ["--agent", "cnap", "--lane-samplers", *samplers]
    elif agent != "ppo":
        command += ["--agent", "cnap", "--sampler", agent]
    return command


def train(args: Args) -> None:
    """Trains every selected run that is not finished, `args.jobs` at a time."""
    pending = [(run_name(env, agent), command) for env, agent in selected_runs(args)
               if (command := train_command(args, env, agent)) is not None]
    if not pending:
        print(f"every selected run under {args.runs_dir} is finished; nothing to train.")
    exit_if_failed(run_commands(pending, args.runs_dir, args.jobs, args.time_limit))


STOPPED_EXITS = (0, 124, 130, 143, -signal.SIGTERM)
"""Exit codes of a training process that did not fail: finished, stopped by its --time-limit, by Ctrl-C or by SIGTERM
(resumable; -SIGTERM where the signal ended it before its handler was installed)."""


def exit_if_failed(failed: list[str]) -> None:
    """Ends the script with exit code 1, naming the runs that failed, if any did."""
    if failed:
        raise SystemExit(f"error: {', '.join(failed)} failed; each one's log says why (the lines above give its last).")


def run_commands(pending: list[tuple[str, list[str]]], runs_dir: Path, jobs: int = 1, time_limit: float | None = None,
                 seconds_needed: Callable[[str], float] | None = None) -> list[str]:
    """Runs each (name, command) line in its own process, `jobs` at a time, in order.

    Each appends its output to `runs_dir/NAME.log` and, when it exits, a line with its wall
    seconds and exit code to `NAME.segments.jsonl`. After `time_limit` seconds the running ones
    are stopped (SIGTERM, once) and the rest are not started. A command whose
    `seconds_needed(NAME)`, asked when its turn comes, is more than the time left but fits a
    whole `time_limit` is passed over: it waits for the next call, and the call ends sooner
    when nothing after it fits either. Ctrl-C or SIGTERM stops the running ones in the same way
    and, once they have exited and their lines are written, ends the script with 130 or 143.

    Returns:
      The names of the commands that failed (an exit code not in `STOPPED_EXITS`), each of
      whose log's last `error:` line (or last line) was printed.
    """
    runs_dir.mkdir(parents=True, exist_ok=True)
    pending = list(pending)
    environment = dict(os.environ)
    # A resumed run compiles the same programs as the segment before it (minutes for a lanes
    # run), so they are kept on disk beside the run folders and read back instead.
    environment.setdefault("JAX_COMPILATION_CACHE_DIR", str(runs_dir / COMPILATION_CACHE))
    if jobs > 1:
        # Each process would otherwise reserve most of the GPU's memory for itself. Reserving
        # 0.9 / jobs up front left too little for 10 processes' CUDA contexts on an H100
        # (cuBLAS and cuSolver failed to start), so each takes what it uses, up to its share.
        environment["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
        environment["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{0.8 / jobs:.3f}"
    deadline = None if time_limit is None else time.monotonic() + time_limit
    running: list[tuple[str, subprocess.Popen, float]] = []
    failed: list[str] = []
    stopping: set[str] = set()
    with _stop_signals() as received:
        while pending or running:
            out_of_time = bool(received) or (deadline is not None and time.monotonic() > deadline)
            while pending and len(running) < jobs and not out_of_time:
                name, command = pending.pop(0)
                if deadline is not None and seconds_needed is not None:
                    needed, left = seconds_needed(name), deadline - time.monotonic()
                    if left < needed <= time_limit:
                        print(f"not started {name}: needs ~{needed:.0f} s, {left:.0f} s left; it waits for the next call", flush=True)
                        continue
                log = (runs_dir / f"{name}.log").open("a")
                print(f"start {name}: {' '.join(command)}", flush=True)
                running.append((name, subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=environment), time.monotonic()))
            if out_of_time:
                pending.clear()
                for name, process, _ in running:
                    if name not in stopping:
                        stopping.add(name)
                        process.terminate()
                        why = "the time limit" if not received else signal.Signals(received[0]).name
                        print(f"stopping {name} at {why}; repeat the command to resume it", flush=True)
            for entry in list(running):
                name, process, started = entry
                if process.poll() is None:
                    continue
                running.remove(entry)
                _record_exit(name, process.returncode, time.monotonic() - started, runs_dir, failed)
            time.sleep(1)
    if received:
        print(f"stopped by {signal.Signals(received[0]).name}; the runs keep their checkpoints: repeat the command to resume them.",
              file=sys.stderr, flush=True)
        raise SystemExit(128 + received[0])
    return failed


@contextlib.contextmanager
def _stop_signals() -> Iterator[list[int]]:
    """The signals (Ctrl-C, SIGTERM) received during the block, first first; caught only in the main thread, which alone may."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return
    previous = {number: signal.signal(number, lambda number, frame: received.append(number)) for number in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield received
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def _record_exit(name: str, exit_code: int, seconds: float, runs_dir: Path, failed: list[str]) -> None:
    """Prints how the process `name` ended, adds it to `failed` if it failed, and appends its segment line."""
    print(f"{name}: exit {exit_code} after {seconds:.0f} s", flush=True)
    if exit_code not in STOPPED_EXITS:
        failed.append(name)
        log_lines = (runs_dir / f"{name}.log").read_text(errors="replace").replace("\r", "\n").strip().splitlines() or ["(empty)"]
        reason = next((line for line in reversed(log_lines) if line.startswith("error:")), log_lines[-1])
        print(f"  {name} failed: {reason} ({runs_dir / f'{name}.log'})", flush=True)
    with (runs_dir / f"{name}.segments.jsonl").open("a") as segments:
        segments.write(json.dumps({"seconds": round(seconds, 1), "exit": exit_code}) + "\n")


def final_return(returns: np.ndarray, fraction: float = 0.1) -> np.ndarray:
    """Per seed, the mean training return `[S]` over the last `fraction` of the updates `[S, U]` that ended episodes (NaN: none did)."""
    last = returns[:, -max(1, int(returns.shape[1] * fraction)):]
    ended = np.isfinite(last)
    return np.where(ended.any(axis=1), np.where(ended, last, 0).sum(axis=1) / np.maximum(ended.sum(axis=1), 1), np.nan)


@dataclasses.dataclass(frozen=True)
class Curve:
    """One agent's training curves and evaluation, from its run folder or its lanes of `ENV-lanes`."""

    updates: np.ndarray
    """`[U]` the logged updates."""
    steps: np.ndarray
    """`[U]` env steps per seed after each of them."""
    returns: np.ndarray
    """`[S, U]` mean training episode return per seed and update."""
    evaluation: dict
    """eval.json's `greedy` / `sampled` summaries (empty while unfinished)."""
    card: str
    """The devices the run trained on."""
    wall_seconds: float
    """Every process of the run, summed over the device calls it was spread over."""
    lanes: int
    """Agents trained in the same run (their lanes share `wall_seconds`)."""
    phase_seconds: dict[str, float]
    """Phase -> seconds, summed over the run's processes that recorded them (processes.jsonl); {} if none did."""


def card_of_run(folder, evaluation: dict) -> str:
    """The devices that trained a run (a `RunFolder`), in order ('A + B': resumed on another), from its processes.jsonl.

    Run folders from before that file have only eval.json's device, that of the evaluating process.
    """
    processes = folder.read_processes()
    if not processes:
        return evaluation.get("device", "n/a")
    return " + ".join(dict.fromkeys(process["device"] for process in processes))


def phase_seconds_of_run(folder) -> dict[str, float]:
    """The seconds of each phase (`compile`, `initialize`, `train`, `evaluate`) of a run (a `RunFolder`), summed over its processes that recorded them."""
    totals: dict[str, float] = {}
    for process in folder.read_processes():
        for name, seconds in process.get("seconds", {}).items():
            totals[name] = totals.get(name, 0.0) + seconds
    return totals


def format_phase_seconds(phases: dict[str, float]) -> str:
    """`compile / train / evaluate` seconds, the initialization counted to training; `n/a` for runs from before they were recorded."""
    if not phases:
        return "n/a"
    train = phases.get("initialize", 0.0) + phases.get("train", 0.0)
    return f"{phases.get('compile', 0.0):.0f} / {train:.0f} / {phases.get('evaluate', 0.0):.0f}"


def read_or_exit(path: Path, read: Callable[[], Any]) -> Any:
    """`read()` of a file of the experiments' run folders, `path`; one that does not read ends the script in one sentence naming it."""
    from cnap_jax.runs.folder import read_run_file

    try:
        return read_run_file(path, read)
    except ValueError as error:
        raise ScriptRefusal(f"{error} Mend or move aside {path}, then run the command again.") from None


def wall_seconds(runs_dir: Path, name: str) -> float:
    """The wall seconds of every process `run_commands` ran for `name`, from its `NAME.segments.jsonl`; NaN without one."""
    segments = runs_dir / f"{name}.segments.jsonl"
    if not segments.exists():
        return float("nan")
    return read_or_exit(segments, lambda: sum(json.loads(line)["seconds"] for line in segments.read_text().splitlines()))


def curves_of_run(args: Args, env: str, agent: str) -> dict[str, Curve]:
    """The curves of one run folder by agent (each sampler of a lanes run); {} before its first logged update.

    A file of the run that does not read ends the script in one sentence naming it.
    """
    from cnap_jax.runs.folder import RunFolder

    folder = RunFolder(args.runs_dir / run_name(env, agent))
    if not folder.metrics_path.exists():
        return {}
    config = read_or_exit(folder.config_path, folder.read_config)
    trained = LANES if config.agent.lane_samplers else "ppo" if config.agent.kind == "ppo" else config.agent.sampler
    if (config.env, trained) != (env, agent):
        raise ScriptRefusal(f"{folder.path} holds a run of {config.env}, {trained}, not of {env}, {agent} as its name says; "
                            "move it aside, then run the command again.")
    metrics = read_or_exit(folder.metrics_path, folder.read_metrics)
    if not metrics["update"].size:
        return {}
    steps, returns = read_or_exit(folder.metrics_path, lambda: (metrics["train/env_steps"][0], metrics["train/episode_return"]))
    evaluation = read_or_exit(folder.eval_path, folder.read_eval)
    wall = wall_seconds(args.runs_dir, run_name(env, agent))
    card = read_or_exit(folder.processes_path, lambda: card_of_run(folder, evaluation))
    phases = read_or_exit(folder.processes_path, lambda: phase_seconds_of_run(folder))
    if agent != LANES:
        return {agent: Curve(metrics["update"], steps, returns, evaluation, card, wall, 1, phases)}
    lanes = config.seeds_by_sampler()
    return {
        sampler: Curve(metrics["update"], steps, returns[seeds], evaluation.get("lanes", {}).get(sampler, {}), card, wall, len(lanes), phases)
        for sampler, seeds in lanes.items()
    }


def selected_curves(args: Args) -> dict[tuple[str, str], Curve]:
    """The selected agents' curves in figure order, from their own run folder or their env's lanes run.

    Where both exist, a finished one (with an evaluation) wins, then the own run folder.
    """
    selected = selected_agents(args)
    lanes = {env: curves_of_run(args, env, LANES) for env in dict.fromkeys(env for env, _ in selected)}
    found = {}
    for env, agent in selected:
        candidates = [curve for curve in (curves_of_run(args, env, agent).get(agent), lanes[env].get(agent)) if curve]
        if candidates:
            found[env, agent] = max(candidates, key=lambda curve: bool(curve.evaluation))  # max keeps the first of equals
    return found


def report(args: Args) -> None:
    """Writes the table, the per-seed curves CSV and the figures from the run folders that exist.

    The table and the CSV are written only once both are computed, and nothing at all without a
    run to report, so that a wrong --runs-dir or a failure while reading the runs leaves the
    earlier results whole; the figures are drawn after them.
    """
    from cnap_jax.failures import write_atomically

    found = selected_curves(args)
    if not found:
        raise ScriptRefusal(f"no run folder under {args.runs_dir} holds a logged update of the selected agents; nothing was written.")
    earlier = args.results_dir / "mujoco_curves.csv"
    if earlier.is_file() and not args.replace and (lost := sorted(curve_keys(earlier) - set(found))):
        raise ScriptRefusal(
            f"{earlier} holds curves that no run folder under {args.runs_dir} holds ({', '.join(map('/'.join, lost))}); "
            "writing it would lose them, so nothing was written. Give another --results-dir (`figure --curves` draws both), "
            "or pass --replace."
        )
    curves: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = {}
    lines = ["# MuJoCo (Figures 4 and 5): ours", "",
             "Training return: per seed, the mean episode return over the last 10% of the updates; "
             "mean +- std over seeds. Evaluation: greedy and sampled policy after training, mean +- std "
             "over all episodes of all seeds. At equal steps: the training return the same way, over the "
             "updates up to the last one of the env's shortest run, so that runs stopped at different "
             "points compare. Wall seconds: every process of the run (compilation, "
             "training, checkpoints and evaluation), summed over the device calls it was spread over; "
             "samplers trained as lanes of one run share it. Compile / train / evaluate: the same processes' "
             "seconds making programs (tracing, lowering, compiling or reading them from the cache), training "
             "(with the initialization and checkpoints) and evaluating, each less its compilation; n/a for "
             "processes from before they were recorded.", "",
             "| env | agent | seeds | env steps | training return | at equal steps | eval greedy | eval sampled | wall seconds | compile / train / evaluate s | card |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    table = io.StringIO()
    writer = csv.writer(table)
    writer.writerow(CURVE_COLUMNS)
    shortest = {env: min(curve.updates[-1] for (run_env, _), curve in found.items() if run_env == env) for env, _ in found}
    for (env, agent), curve in found.items():
        curves[env, agent] = curve.steps, curve.returns
        for seed in range(curve.returns.shape[0]):
            for update, step, value in zip(curve.updates, curve.steps, curve.returns[seed]):
                writer.writerow([env, agent, seed, update, int(step), f"{value:.4f}"])
        summary = lambda mode: (  # noqa: E731
            f"{curve.evaluation[mode]['mean']:.1f} +- {curve.evaluation[mode]['std']:.1f}" if mode in curve.evaluation else "unfinished"
        )
        final = final_return(curve.returns)
        up_to_shortest = curve.updates <= shortest[env]
        equal = final_return(curve.returns[:, up_to_shortest])
        wall = f"{curve.wall_seconds:.0f}" + (f" ({curve.lanes} lanes)" if curve.lanes > 1 else "")
        lines.append(
            f"| {env} | {'PPO' if agent == 'ppo' else 'CNAP ' + SAMPLER_TITLES[agent]} | {curve.returns.shape[0]} | "
            f"{int(curve.steps[-1]):,} | {final.mean():.1f} +- {final.std():.1f} | "
            f"{equal.mean():.1f} +- {equal.std():.1f} at {int(curve.steps[up_to_shortest][-1]):,} | {summary('greedy')} | "
            f"{summary('sampled')} | {wall} | {format_phase_seconds(curve.phase_seconds)} | {curve.card} |"
        )
    lines += [""] + improvement_lines(curves)
    args.results_dir.mkdir(parents=True, exist_ok=True)
    write_atomically(args.results_dir / "mujoco_curves.csv", table.getvalue())
    write_atomically(args.results_dir / "mujoco.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    draw_figures(curves, args.results_dir)


def improvement_lines(curves: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]) -> list[str]:
    """A markdown section: per env, every CNAP agent's final training return against PPO's, with
    rliable's intervals and P(CNAP > PPO), from curves ((env, agent) -> steps `[U]`, returns `[S, U]`)."""
    from cnap_jax import stats  # Here only: training needs no statistics library.

    lines = ["## CNAP against PPO: probability of improvement", "",
             "Per seed, the training return over the last 10% of the updates up to the shorter run's last update "
             "(`at env steps`), as in the table above; mean over seeds with its 95% stratified-bootstrap interval, "
             "and P(CNAP > PPO), the probability that a seed of CNAP beats a seed of PPO (0.5: no difference), with "
             "its bootstrap interval (rliable, `cnap_jax.stats`). Five seeds a side give wide intervals.", "",
             "| env | agent | seeds | at env steps | CNAP, mean [95% CI] | PPO, mean [95% CI] | P(CNAP > PPO) [95% CI] |",
             "|---|---|---|---|---|---|---|"]
    for (env, agent), (steps, returns) in curves.items():
        if agent == "ppo" or (env, "ppo") not in curves:
            continue
        ppo_steps, ppo_returns = curves[env, "ppo"]
        common = min(steps[-1], ppo_steps[-1])
        cnap, ppo = final_return(returns[:, steps <= common]), final_return(ppo_returns[:, ppo_steps <= common])
        lines.append(
            f"| {env} | CNAP {SAMPLER_TITLES[agent]} | {len(cnap)} vs {len(ppo)} | {int(common):,} | {stats.mean(cnap).text(1)} | "
            f"{stats.mean(ppo).text(1)} | {stats.probability_of_improvement(cnap, ppo).text()} |"
        )
    return lines


def improvement(args: Args) -> None:
    """Writes `mujoco_improvement.md`, `improvement_lines` of the curves CSVs of earlier reports (`--curves`)."""
    from cnap_jax.failures import write_atomically

    if not args.curves:
        raise ScriptRefusal("improvement needs --curves, the mujoco_curves.csv files to compare.")
    args.results_dir.mkdir(parents=True, exist_ok=True)
    sources = ", ".join(f"`{path}`" for path in args.curves)
    lines = ["# MuJoCo (Figures 4 and 5): CNAP against PPO", "", f"From {sources}.", ""]
    curves = read_curves(args.curves, selected_agents(args))
    if not any(agent != "ppo" and (env, "ppo") in curves for env, agent in curves):
        raise ScriptRefusal(f"{', '.join(map(str, args.curves))} hold no CNAP curve beside PPO's of the selected envs; nothing was written.")
    lines += improvement_lines(curves)
    path = args.results_dir / "mujoco_improvement.md"
    write_atomically(path, "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {path}")


CURVE_COLUMNS = ("env", "agent", "seed", "update", "env_steps", "episode_return")
"""The columns of `mujoco_curves.csv`: one row per run, seed and update."""


def curve_keys(path: Path) -> set[tuple[str, str]]:
    """The (env, agent) pairs whose curves a `mujoco_curves.csv` holds."""
    with path.open(newline="") as file:
        return {(row["env"], row["agent"]) for row in csv.DictReader(file)}


def read_curves(paths: tuple[Path, ...], selected: list[tuple[str, str]]) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """The selected (env, agent) curves of `mujoco_curves.csv` files: env steps `[U]` and returns `[S, U]` (NaN: no episode ended)."""
    missing = [str(path) for path in paths if not path.is_file()]
    if missing:
        raise ScriptRefusal(f"--curves {' '.join(missing)}: no such file; name the mujoco_curves.csv of earlier reports.")
    rows: dict[tuple[str, str], dict[int, dict[int, tuple[int, float]]]] = {}
    for path in paths:
        with path.open(newline="") as file:
            by_run = {}
            reader = csv.DictReader(file)
            if not set(CURVE_COLUMNS) <= set(reader.fieldnames or ()):
                raise ScriptRefusal(f"--curves {path} is not a report's mujoco_curves.csv: it lacks the columns "
                                    f"{', '.join(sorted(set(CURVE_COLUMNS) - set(reader.fieldnames or ())))}.")
            for row in reader:
                seeds = by_run.setdefault((row["env"], row["agent"]), {})
                seeds.setdefault(int(row["seed"]), {})[int(row["update"])] = int(row["env_steps"]), float(row["episode_return"])
        rows.update(by_run)
    curves = {}
    for key in (pair for pair in selected if pair in rows):
        seeds = rows[key]
        first_seed = seeds[min(seeds)]
        updates = sorted(first_seed)
        steps = np.array([first_seed[update][0] for update in updates])
        returns = np.array([[seeds[seed][update][1] for update in updates] for seed in sorted(seeds)])
        curves[key] = steps, returns
    return curves


def figures_from_curves(args: Args) -> None:
    """Draws the figures from the curves CSVs of earlier reports (`--curves`)."""
    if not args.curves:
        raise ScriptRefusal("figure needs --curves, the mujoco_curves.csv files to draw.")
    args.results_dir.mkdir(parents=True, exist_ok=True)
    draw_figures(read_curves(args.curves, selected_agents(args)), args.results_dir)


def draw_figures(curves: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]], results_dir: Path) -> None:
    """`figure4.png` / `figure5.png` in `results_dir`: a row of sampler panels per env with curves ((env, agent) -> steps `[U]`, returns `[S, U]`)."""
    from matplotlib.figure import Figure

    from cnap_jax.runs.curves import draw_curve

    for figure_number, figure_envs in FIGURES.items():
        # A row per env with curves, so that a report of one env draws no empty panels.
        envs = [env for env in figure_envs if any(curve_env == env for curve_env, _ in curves)]
        if not envs:
            continue
        figure = Figure(figsize=(16, 3.5 * len(envs)))
        axes = figure.subplots(len(envs), len(SAMPLERS), squeeze=False)
        for row, env in enumerate(envs):
            for column, sampler in enumerate(SAMPLERS):
                axis = axes[row, column]
                for agent, label, color in (("ppo", "PPO", "tab:blue"), (sampler, "CNAP", "tab:red"),
                                            ("expand_all", "CNAP expand-all", "tab:green")):
                    if (env, agent) not in curves or (agent == "expand_all" and env != "swimmer"):
                        continue
                    draw_curve(axis, *curves[env, agent], label, color)
                axis.set_title(f"{env}: {SAMPLER_TITLES[sampler]}", fontsize=9)
                axis.set_xlabel("environment steps", fontsize=8)
                axis.grid(alpha=0.3)
                if column == 0:
                    axis.set_ylabel("episode return")
                if axis.lines:
                    axis.legend(fontsize=7)
        figure.tight_layout()
        figure.savefig(results_dir / f"figure{figure_number}.png", dpi=110)
        print(f"wrote {results_dir / f'figure{figure_number}.png'}")


def frames(args: Args) -> None:
    """One PNG per env: 8 frames of one greedy evaluation episode of PPO (top) and CNAP Manual-Gaussian (bottom)."""
    from cnap_jax.runs import rendering

    rendering.select_gl_backend()  # Before mujoco is imported.
    from matplotlib.figure import Figure

    from cnap_jax.runs.folder import RunFolder
    from cnap_jax.runs.trained import load_run, record_seed_episode

    def trained(name: str) -> bool:  # What load_run reads: a checkpoint, or a finished run's params/.
        folder = RunFolder(args.runs_dir / name)
        return folder.has_checkpoint() or folder.params_path.is_dir()

    args.results_dir.mkdir(parents=True, exist_ok=True)
    for env in (env for figure in args.figures for env in FIGURES[figure] if not args.envs or env in args.envs):
        rows = []
        for agent, label in (("ppo", "PPO"), ("manual_gaussian", "CNAP (Manual-Gaussian)")):
            candidates = (agent, LANES) if agent in SAMPLERS else (agent,)
            found = [name for name in candidates if trained(run_name(env, name))]
            run = load_run(args.runs_dir / run_name(env, found[0])) if found else None
            if run is None or (found[0] == LANES and agent not in run.config.agent.samplers):
                continue
            # Seed 0 of the agent: of its lane in a lanes run, with the same keys as seed 0 of a run of its own.
            seed_index = int(run.config.seeds_by_sampler()[agent][0]) if found[0] == LANES else 0
            states, episode_return = record_seed_episode(run, greedy=True, seed_index=seed_index)
            episode = rendering.episode_frames(env, states)
            title = f"{label}: seed 0 after {run.step} updates, return {episode_return:.1f} over {len(episode)} steps"
            rows.append((title, rendering.frame_strip(episode)))
        if not rows:
            print(f"no frames of {env}: no run folder under {args.runs_dir} holds a checkpoint or final params/ of PPO or CNAP "
                  "(Manual-Gaussian)", flush=True)
            continue
        figure = Figure(figsize=(16, 2.3 * len(rows)))
        for index, (title, strip) in enumerate(rows):
            axis = figure.add_subplot(len(rows), 1, index + 1)
            axis.imshow(strip)
            axis.set_title(title, fontsize=10)
            axis.axis("off")
        figure.tight_layout()
        path = args.results_dir / f"frames_{env}.png"
        figure.savefig(path, dpi=100)
        print(f"wrote {path}")


def main(args: Args) -> None:
    from cnap_jax.failures import check_script_arguments

    check_script_arguments(
        {"--seeds": args.seeds, "--num-envs": args.num_envs, "--total-steps": args.total_steps, "--eval-episodes": args.eval_episodes,
         "--jobs": args.jobs},
        {"--runs-dir": args.runs_dir, "--results-dir": args.results_dir},
    )
    {"train": train, "report": report, "figure": figures_from_curves, "improvement": improvement, "frames": frames}[args.command](args)


if __name__ == "__main__":
    run_script(lambda: main(tyro.cli(Args)))
