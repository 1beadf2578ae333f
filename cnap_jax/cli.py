"""`python -m cnap_jax.train`: train with a preset, checkpoint, evaluate, and write a run folder.

A run folder holds `config.json`, `checkpoints/` (the last few train states, see
`cnap_jax.training.checkpoints`), `metrics.csv` and `tensorboard/` (see `cnap_jax.training.metrics_log`),
and at the end `eval.json`, `learning_curve.png` and `params/` (final parameters and
observation statistics). `--resume RUN_DIR` continues a run from its newest good checkpoint.

`eval.json` holds the `greedy` and `sampled` return summaries over all seeds (with
`--lane-samplers` also `lanes`, the same per sampler), `train_seconds` (the training chunks
of this process only), `resumed_at_update` (the update this process started from; 0 for
a new run), so a resumed run's `train_seconds` is not mistaken for the whole run's, and
`jax`, `device` and `code` (the package's git commit, `+changes` if edited; `unknown` outside
a checkout; see `cnap_jax.runs.provenance`). `processes.jsonl` has a line per training process
of the run (`resumed_at_update`, `jax`, `device`, `code`, `started`, and for CNAP
`executor_sha256`, the frozen executor's checksum, which `--resume` and `cnap_jax.evaluate`
check): a run resumed on other machines or code says so. When the process
ends, stopped or not, its line gets `seconds` (`compile`: tracing, lowering and compiling or
reading programs from the cache; `initialize`, `train`, `evaluate`: each phase less its
compilation) and `cache_hits`.

While a process trains into a run folder it holds the folder's lock (`cnap_jax.runs.run_lock`);
SIGTERM, SIGINT and `--time-limit` stop it with a checkpoint (`cnap_jax.training.stopping`); and an
expected failure ends in one sentence instead of a traceback (`cnap_jax.failures`, `--debug`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import importlib.util
import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated

import jax
import tyro

from cnap_jax.agents.samplers import SAMPLERS
from cnap_jax.config import ENVS, MUJOCO_ENVS, ConfigError, PPOConfig, TrainConfig, preset, presets_env
from cnap_jax.executors import SHIPPED_EXECUTORS
from cnap_jax.failures import Terminated, check_writable_folder, quiet_library_noise, report, sigterm_raises, stopped_by
from cnap_jax.gnn_executor.storage import ExecutorLoadError
from cnap_jax.progress import COMPILATION_CACHE_FOLDER, use_compilation_cache
from cnap_jax.runs.folder import RunFolder
from cnap_jax.runs.run_lock import LOCK_FILE, RunLocked
from cnap_jax.runs.trained import abstract_train_state, check_executor_unchanged, trainer_for
from cnap_jax.runs.training_run import train_run
from cnap_jax.training.checkpoints import (
    Checkpoint,
    CheckpointError,
    CheckpointSettings,
    check_holds_checkpoints,
    config_to_json,
    restore_latest,
    set_aside,
)
from cnap_jax.training.chunked import NonFiniteError, chunk_size
from cnap_jax.training.loop import Trainer
from cnap_jax.training.memory_estimate import check_fits
from cnap_jax.training.metrics_log import MetricsLogDamaged
from cnap_jax.training.parallel import (
    OtherProcessFailed,
    check_divisible,
    failing_together,
    gather_text,
    initialize_distributed,
    is_writer,
    make_mesh,
)
from cnap_jax.training.stopping import RESUME_COMMAND, TIME_LIMIT_EXIT_CODE, TrainingStopped
from cnap_jax.validation import validate

DEFAULT_KEEP_CHECKPOINTS = 3
PAPER_HUMANOID_CPU_NOTE = "humanoid's 1e6 steps: about 25 min on a shared 2-core CPU, 2 of them compiling, then the evaluation"
"""What the README measured for `python -m cnap_jax.train --env humanoid` on the CPU."""
EXECUTOR_HELP = (
    "CNAP executor: " + ", ".join(f"{name} ({spec.summary})" for name, spec in SHIPPED_EXECUTORS.items())
    + " or the folder of one; default: the preset's."
)
"""--executor's help, from the registry of shipped executors."""
ENV_HELP = f"Environment: {', '.join(ENVS)}, or one added by cnap_jax.envs.register_env (required unless --resume)."
"""--env's help, from the list of shipped envs."""
SAMPLER_HELP = "CNAP neighbour sampler: " + ", ".join(f"{name} ({spec.summary})" for name, spec in SAMPLERS.items()) + "."
"""--sampler's help, from the registry of samplers."""


CNAP_ONLY_FIELDS = (
    "executor", "sampler", "lane_samplers", "num_neighbours", "gnn_steps", "transition_coef", "pretrain_episodes", "planning",
)
"""AgentConfig fields that only the cnap agent reads."""


def check_agent_overrides(kind: str, overridden: list[str]) -> None:
    """Raises ConfigError naming the overridden AgentConfig fields that agent `kind` ignores (CNAP's, for ppo)."""
    ignored = [f"agent.{name}" for name in overridden if kind != "cnap" and name in CNAP_ONLY_FIELDS]
    if ignored:
        verb, pronoun = ("applies", "it") if len(ignored) == 1 else ("apply", "them")
        raise ConfigError(f"{', '.join(ignored)} only {verb} to the cnap agent; drop {pronoun} or pass --agent cnap.")


def total_steps_rounding(ppo: PPOConfig) -> str | None:
    """How `total_steps` is rounded down to whole rollouts, for the run's header; None when it is a whole number of them."""
    if ppo.total_steps % ppo.batch_size == 0:
        return None
    return (
        f"total_steps {ppo.total_steps:,} rounded down to {ppo.num_updates * ppo.batch_size:,}: whole rollouts of "
        f"{ppo.num_envs} envs x {ppo.unroll_length} steps"
    )



@dataclasses.dataclass(frozen=True)
class TrainArgs:
    """Train a CNAP or PPO Baseline agent, evaluate it and save the run."""

    env: Annotated[str | None, tyro.conf.arg(help=ENV_HELP)] = None
    """Environment (its help is ENV_HELP)."""
    agent: str = "ppo"
    """Agent: ppo (the paper's PPO Baseline) or cnap."""
    preset: str = "paper"
    """Hyperparameters: paper (the paper's regime), fast (thousands of parallel envs, for a GPU) or authors (the authors' released code's settings where they are config fields)."""
    seeds: int = 1
    """Seeds trained at once under jax.vmap."""
    seed: int = 0
    """Base seed."""
    total_steps: int | None = None
    """Environment steps to train for; default: the preset's."""
    num_envs: int | None = None
    """Parallel environments; default: the preset's."""
    unroll_length: int | None = None
    """Steps each environment takes per rollout; default: the preset's."""
    epochs: int | None = None
    """PPO epochs per rollout; default: the preset's."""
    minibatches: int | None = None
    """Minibatches per epoch; must divide num_envs * unroll_length; default: the preset's."""
    episode_length: int | None = None
    """Time limit in steps; default: the environment's (999 for mountaincar, 1000 for MuJoCo)."""
    bins: int | None = None
    """Bins per action dimension; default: the preset's."""
    executor: Annotated[str | None, tyro.conf.arg(help=EXECUTOR_HELP)] = None
    """CNAP executor (its help is EXECUTOR_HELP)."""
    sampler: Annotated[str | None, tyro.conf.arg(help=SAMPLER_HELP)] = None
    """CNAP neighbour sampler (its help is SAMPLER_HELP)."""
    lane_samplers: tuple[str, ...] | None = None
    """CNAP: several samplers trained side by side in one program, --seeds split evenly among them in this order (replaces --sampler)."""
    neighbours: int | None = None
    """CNAP: K, actions expanded per tree node; default: the preset's."""
    gnn_steps: int | None = None
    """CNAP: d, tree depth and executor rounds (1-3); default: the preset's."""
    transition_coef: float | None = None
    """CNAP: weight of the transition model's TransE loss; default: the preset's."""
    pretrain_episodes: int | None = None
    """CNAP: random-action episodes the transition model is pre-trained on (0: none); default: the preset's."""
    planning: str | None = None
    """CNAP: what the heads read beside z: executor (CNAP), zeroed (zeros: the planning ablation) or none (no tree: PPO with CNAP's TransE encoder); default: executor."""
    policy_head_init: str | None = None
    """Policy-head init: orthogonal (gain 0.01) or pytorch (torch.nn.Linear's default, as the authors' code); default: the preset's."""
    flat_optimizer: bool = False
    """Clip and Adam on one flat vector of all parameters, not leaf by leaf: a shorter minibatch step on a GPU (benchmarks/RESULTS.md), rounding differently."""
    eval_episodes: int | None = None
    """Evaluation episodes per seed; default: 100 (when resuming: the run's)."""
    out: Path = Path("runs")
    """Folder that receives the run folder."""
    name: str | None = None
    """Name of the run folder under --out; default: ENV-AGENT-YYYYmmdd-HHMMSS."""
    resume: Path | None = None
    """Continue the run in this folder from its newest good checkpoint. Alone, it keeps the run's settings; with --env, the settings given must match the run's."""
    checkpoint_every: int | None = None
    """Updates between checkpoints; default: about 20 per run (when resuming: the run's)."""
    keep_checkpoints: int | None = None
    """Most recent checkpoints kept; default: 3 (when resuming: the run's)."""
    devices: int = 1
    """Devices to train on (0: all of them, on every host of a multi-host run); the environments or seeds are split over them, see --parallel."""
    parallel: str = "data"
    """With several devices: data (environments sharded, gradients reduced) or seeds (seeds placed per device)."""
    wandb: bool = False
    """Also log to Weights & Biases (needs pip install wandb)."""
    wandb_project: str = "cnap_jax"
    """Weights & Biases project for --wandb."""
    debug: bool = False
    """Show the full traceback of a failure instead of its one-sentence description."""
    time_limit: float | None = None
    """Seconds this process may train for: before a chunk that would pass it, save a checkpoint and exit with 124 (continue with --resume)."""
    compilation_cache: bool = True
    """Keep the compiled programs in a jax_cache folder beside the run folder (JAX's persistent compilation cache; JAX_COMPILATION_CACHE_DIR names another), so that --resume and a repeated run read them back instead of compiling them again."""


def config_from_args(args: TrainArgs) -> TrainConfig:
    """The preset for `args.env`, with the command line's overrides applied."""
    if args.env is None:
        raise ConfigError("env is required: pass --env NAME (or --resume RUN_DIR to continue a run).")
    if args.sampler is not None and args.lane_samplers is not None:
        raise ConfigError("give --sampler or --lane-samplers, not both.")
    config = preset(args.env, args.preset)
    ppo_overrides = {
        "total_steps": args.total_steps,
        "num_envs": args.num_envs,
        "unroll_length": args.unroll_length,
        "num_epochs": args.epochs,
        "num_minibatches": args.minibatches,
        "flat_optimizer": args.flat_optimizer or None,
    }
    agent_overrides = {
        "kind": args.agent,
        "num_bins": args.bins,
        # Absolute, so that the run's config names the same executor from any working directory (--resume, evaluate).
        "executor": args.executor if args.executor in (None, *SHIPPED_EXECUTORS) else str(Path(args.executor).absolute()),
        "sampler": args.sampler,
        "lane_samplers": args.lane_samplers,
        "num_neighbours": args.neighbours,
        "gnn_steps": args.gnn_steps,
        "transition_coef": args.transition_coef,
        "pretrain_episodes": args.pretrain_episodes,
        "planning": args.planning,
        "policy_head_init": args.policy_head_init,
    }
    given = lambda overrides: {k: v for k, v in overrides.items() if v is not None}  # noqa: E731
    check_agent_overrides(args.agent, [name for name in given(agent_overrides) if name != "kind"])
    config = dataclasses.replace(
        config,
        ppo=dataclasses.replace(config.ppo, **given(ppo_overrides)),
        agent=dataclasses.replace(config.agent, **given(agent_overrides)),
        episode_length=args.episode_length if args.episode_length is not None else config.episode_length,
        seed=args.seed,
        num_seeds=args.seeds,
        eval_episodes=args.eval_episodes if args.eval_episodes is not None else config.eval_episodes,
    )
    validate(config)
    return config


def new_run_dir(args: TrainArgs) -> Path:
    """The folder a new run of `args` trains into: `--out/--name`, by default `ENV-AGENT-TIMESTAMP`.

    Raises:
      ConfigError: the settings are invalid (checked first, so that no folder is made for them).
    """
    config = config_from_args(args)
    name = args.name or f"{config.env}-{config.agent.kind}-{time.strftime('%Y%m%d-%H%M%S')}"
    return Path(os.path.abspath(args.out / name))  # Without `..`, which mkdir would resolve by making the folder before it.


def prepare_new_run(args: TrainArgs, run_dir: Path | None = None) -> tuple[Trainer, Path, CheckpointSettings]:
    """The trainer, run folder (default: `new_run_dir(args)`) and checkpoint settings of a new run.

    A folder left by a run killed before its first checkpoint is cleared and used. The processes
    of a multi-host run check the folder between two barriers, where none of them writes it.

    Raises:
      CheckpointError: the run folder holds something already (its lock file aside).
    """
    with failing_together("to build the agent"):
        config = config_from_args(args)
        trainer = trainer_for(config)
    run_dir = run_dir or new_run_dir(args)
    folder = RunFolder(run_dir)
    with failing_together("to clear the run folder"):
        if is_writer() and folder.stopped_before_first_checkpoint():
            # Killed before it saved update 0 (SIGKILL skips the clean-up of _train_locked); the writer holds the lock.
            print(f"note: {run_dir} holds a run that stopped before its first checkpoint; it is started anew.")
            folder.clear()
    with failing_together("to check the run folder"):  # Its end: before process 0 writes the folder.
        if folder.checkpoints_path.exists():
            raise CheckpointError(f"{run_dir} already holds a run; continue it with --resume {run_dir} or choose another --name.")
        if folder.holds_files():
            raise CheckpointError(f"{run_dir} exists and is not empty; choose another --name or --out.")
    settings = CheckpointSettings(
        every=args.checkpoint_every or chunk_size(config.ppo.num_updates),
        keep=args.keep_checkpoints or DEFAULT_KEEP_CHECKPOINTS,
    )
    return trainer, run_dir, settings


def prepare_resume(args: TrainArgs) -> tuple[Trainer, Path, CheckpointSettings, Checkpoint]:
    run_dir = args.resume.absolute()
    with failing_together("to read the run's checkpoints"):  # Its end: before process 0 moves the rejected ones.
        requested = config_from_args(args) if args.env is not None else None
        check_executor_unchanged(RunFolder(run_dir))
        checkpoint = restore_latest(run_dir, abstract_train_state, requested)
        config = checkpoint.config
        if args.eval_episodes is not None:
            config = dataclasses.replace(config, eval_episodes=args.eval_episodes)
        trainer = trainer_for(config)
    with failing_together("to set the unusable checkpoints aside"):  # Its end: before any process lists the steps again.
        if checkpoint.rejected and is_writer():
            moved = set_aside(run_dir, [step for step, _ in checkpoint.rejected])
            for (step, reason), path in zip(checkpoint.rejected, moved):
                print(f"warning: checkpoint {step} is unusable ({reason}); moved to {path}.", file=sys.stderr)
    settings = CheckpointSettings(
        every=args.checkpoint_every or checkpoint.settings.every,
        keep=args.keep_checkpoints or checkpoint.settings.keep,
    )
    return trainer, run_dir, settings, checkpoint


def _print_header(trainer: Trainer, args: TrainArgs) -> None:
    config = trainer.config
    ppo = config.ppo
    num_devices = args.devices or jax.device_count()
    print(
        f"{config.env}: agent {config.agent.kind}, {config.num_seeds} seed(s), {ppo.num_updates} updates of "
        f"{ppo.num_envs} envs x {ppo.unroll_length} steps ({ppo.num_updates * ppo.batch_size:,} steps), "
        f"{config.agent.num_bins} bins, {num_devices} {jax.devices()[0].platform} device(s)"
        + (f", {args.parallel} parallel" if num_devices > 1 else "")
        + (f" ({rounding})" if (rounding := total_steps_rounding(ppo)) else "")
    )
    if presets_env(config.env) in MUJOCO_ENVS and ppo.num_envs == 1 and jax.default_backend() == "cpu":
        print(
            f"note: {config.env} with one environment at a time (the paper's preset) is a long run on a CPU "
            f"({PAPER_HUMANOID_CPU_NOTE}); on a GPU, --preset fast trains {preset(config.env, 'fast').ppo.num_envs} environments at once."
        )


def _train_locked(args: TrainArgs, run_dir: Path) -> int:
    """Prepares, trains and evaluates the run in `run_dir`, whose lock this process holds; returns the exit code.

    A new run that fails before it has checkpointed any training (an out-of-memory compilation,
    say) is removed, so that its name can be used again with other settings. A second Ctrl-C is
    no failure of the settings: it keeps checkpoint 0, which holds CNAP's transition pre-training.
    """
    if args.compilation_cache:
        use_compilation_cache(run_dir.parent / COMPILATION_CACHE_FOLDER)
    resume = None
    if args.resume is not None:
        trainer, run_dir, settings, resume = prepare_resume(args)
        folder = RunFolder(run_dir)
        if resume.step == trainer.config.ppo.num_updates and folder.is_evaluated():
            print(
                f"{run_dir} has finished all {resume.step} updates and its {folder.eval_path.name} is left as it is; evaluate it "
                f"again with: python -m cnap_jax.evaluate {run_dir} --episodes {trainer.config.eval_episodes}"
            )
            return 0
    else:
        trainer, run_dir, settings = prepare_new_run(args, run_dir)
    with failing_together("to check the devices"):
        check_divisible(trainer, make_mesh(args.devices), args.parallel)
        check_fits(trainer, args.devices or jax.device_count())
    _print_header(trainer, args)
    if resume is not None:
        print(f"resuming {run_dir} from checkpoint {resume.step} of {trainer.config.ppo.num_updates} updates")
    try:
        train_run(
            trainer, run_dir, settings, resume, args.wandb_project if args.wandb else None, args.devices, args.parallel,
            args.time_limit,
        )
    except NonFiniteError as error:
        print(f"error: {error}", file=sys.stderr)
        return 3
    except TrainingStopped as stopped:
        print(stopped, file=sys.stderr)
        if stopped.exit_code == TIME_LIMIT_EXIT_CODE and resume is not None and stopped.update == resume.step:
            # 124 asks a job script to resubmit, which would then loop without end.
            print(f"error: the time limit of {args.time_limit:g} s ran out before this process trained an update (compiling "
                  "takes part of it); give a longer --time-limit.", file=sys.stderr)
            return 2
        return stopped.exit_code
    except BaseException as error:
        folder = RunFolder(run_dir)
        kept_after = -1 if isinstance(error, (KeyboardInterrupt, Terminated)) else 0
        if is_writer() and resume is None and not folder.has_checkpoint(after=kept_after):
            folder.remove()
        raise
    return 0


RESUME_FIELDS = (
    "resume", "eval_episodes", "checkpoint_every", "keep_checkpoints", "devices", "parallel", "wandb", "wandb_project", "debug",
    "time_limit", "compilation_cache",
)
"""TrainArgs fields that a resumed run reads; the others set up a new run."""


def flags_ignored_on_resume(args: TrainArgs) -> list[str]:
    """The flags given away from their defaults that `--resume` without `--env` does not read, as `--flag-name`."""
    defaults = TrainArgs()
    return [
        "--" + field.name.replace("_", "-") for field in dataclasses.fields(TrainArgs)
        if field.name not in RESUME_FIELDS and getattr(args, field.name) != getattr(defaults, field.name)
    ]


def check_arguments(args: TrainArgs) -> Path:
    """Checks what needs neither a trainer nor a compilation; returns the run folder to lock.

    Raises:
      ConfigError: a flag is invalid, --out cannot hold a run folder, or the processes of a
        multi-host run were given different settings.
      CheckpointError: --resume names no folder.
      OtherProcessFailed: another process of a multi-host run failed these checks.
    """
    with failing_together("to check its arguments"):
        run_dir = _check_arguments_here(args)
    return agreed_run_dir(args, run_dir)


def _check_arguments_here(args: TrainArgs) -> Path:
    """`check_arguments` on this process alone: the run folder it names."""
    if args.wandb and importlib.util.find_spec("wandb") is None:
        raise ConfigError("--wandb needs the wandb package: pip install wandb, or drop --wandb.")
    if jax.process_count() > 1 and args.devices not in (0, jax.device_count()):
        raise ConfigError(f"a run of {jax.process_count()} processes trains on the devices of all of them: pass --devices 0.")
    for flag, value in (("checkpoint_every", args.checkpoint_every), ("keep_checkpoints", args.keep_checkpoints)):
        if value is not None and value < 1:
            raise ConfigError(f"{flag} must be positive; got {value}.")
    if args.name is not None and (Path(args.name).is_absolute() or ".." in Path(args.name).parts or not args.name.strip("/.")):
        raise ConfigError(f"--name names a folder under --out; got {args.name!r}, which leaves it or is empty.")
    name_max = os.pathconf("/", "PC_NAME_MAX")
    if args.name is not None and (longest := max(len(part.encode()) for part in Path(args.name).parts)) > name_max:
        raise ConfigError(f"--name's folder names may have at most {name_max} bytes here; got one of {longest} bytes.")
    if args.time_limit is not None and not args.time_limit > 0:
        raise ConfigError(f"time_limit must be a positive number of seconds; got {args.time_limit}.")
    if args.resume is not None:
        defaults = TrainArgs()
        if folder_flags := [flag for flag, field in (("--out", "out"), ("--name", "name")) if getattr(args, field) != getattr(defaults, field)]:
            raise ConfigError(f"{' and '.join(folder_flags)} name a new run's folder, and --resume continues {args.resume} where "
                              "it is; drop them.")
        if args.env is None and (ignored := flags_ignored_on_resume(args)):
            raise ConfigError(f"{', '.join(ignored)} would be ignored: --resume alone keeps the run's settings; drop them, "
                              "or add --env to check them against the run's.")
        if not args.resume.is_dir():
            raise CheckpointError(f"--resume {args.resume}: there is no such folder.")
        if not (args.resume / LOCK_FILE).exists():  # A folder that no run ever held: refused before its lock file is made.
            check_holds_checkpoints(args.resume)
        return args.resume.absolute()
    check_writable_folder(args.out)
    return new_run_dir(args)


def agreed_run_dir(args: TrainArgs, run_dir: Path) -> Path:
    """The run folder of every process of a multi-host run: process 0's, whose clock names a new one unless --name does.

    Raises:
      ConfigError: the processes' --out, --name, --resume or training settings differ.
    """
    config = config_from_args(args) if args.env is not None else None  # --resume alone: the checkpoint's settings.
    settings = "" if config is None else hashlib.sha256(json.dumps(config_to_json(config), sort_keys=True).encode()).hexdigest()
    gathered = [text.split("\n", 1) for text in gather_text(f"{settings}\n{run_dir}")]
    clock_named = args.resume is None and args.name is None
    named_folders = {Path(folder).parent if clock_named else Path(folder) for _, folder in gathered}
    if len(named_folders) > 1:
        flags = "--resume" if args.resume is not None else "--out and --name"
        raise ConfigError(f"the processes of this run name different run folders ({', '.join(map(str, sorted(named_folders)))}); "
                          f"give every process the same {flags}.")
    if len({digest for digest, _ in gathered}) > 1:
        raise ConfigError("the processes of this run were given different training settings; give every process the same command.")
    return Path(gathered[0][1])


def _keeps_checkpoints(run_dir: Path | None) -> bool:
    """Whether the failed command's run folder holds a checkpoint to resume from; False where the path itself fails (too long, say)."""
    try:
        return run_dir is not None and RunFolder(run_dir).has_checkpoint()
    except OSError:
        return False


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(TrainArgs, args=argv, prog="python -m cnap_jax.train")
    initialize_distributed()
    run_dir = args.resume
    with quiet_library_noise(args.debug), sigterm_raises():
        try:
            run_dir = check_arguments(args)
            with contextlib.ExitStack() as held:
                with failing_together("to lock the run folder"):
                    if is_writer():  # The processes of a multi-host run share the folder: the first holds it for all.
                        held.enter_context(RunFolder(run_dir).lock())
                return _train_locked(args, run_dir)
        except (ConfigError, CheckpointError, MetricsLogDamaged, RunLocked, ExecutorLoadError, OtherProcessFailed) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        except (KeyboardInterrupt, Terminated) as stop:
            kept = _keeps_checkpoints(run_dir)
            stopped, exit_code = stopped_by(stop)
            print(f"{stopped}; " + (f"continue from the newest checkpoint with: {RESUME_COMMAND} {run_dir}" if kept else "nothing was kept."), file=sys.stderr)
            return exit_code
        except Exception as error:  # noqa: BLE001 - report() re-raises what it cannot put in a sentence.
            if _keeps_checkpoints(run_dir):
                hint = f"The run folder keeps its checkpoints; once that is fixed, continue with: {RESUME_COMMAND} {run_dir}"
            else:
                hint = "Nothing of the run was kept; once that is fixed, run the command again."
            return report(error, args.debug, hint)
