"""`python -m cnap_jax.evaluate RUN_DIR`: the return of a trained run, and a video or frames of an episode.

Prints mean +- std of the undiscounted return over `--episodes` episodes of every seed (with
the same evaluation keys as training's final evaluation, so the same number of episodes
reproduces its `eval.json`), and with `--video` or `--frames` records one episode of the
first seed and writes it as an MP4 or as a strip of 8 frames.
"""

from __future__ import annotations

from cnap_jax.runs import rendering

# Before anything imports mujoco, which reads MUJOCO_GL once.
rendering.select_gl_backend()

import dataclasses  # noqa: E402
import sys  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import NoReturn  # noqa: E402

import tyro  # noqa: E402

from cnap_jax.config import ConfigError  # noqa: E402
from cnap_jax.envs import make_env  # noqa: E402
from cnap_jax.failures import (  # noqa: E402
    Terminated,
    check_writable_file,
    exit_process,
    quiet_library_noise,
    report,
    sigterm_raises,
    stopped_by,
)
from cnap_jax.gnn_executor.storage import ExecutorLoadError  # noqa: E402
from cnap_jax.runs.episodes import evaluate_seeds, format_summaries  # noqa: E402
from cnap_jax.runs.trained import TrainedRun, eval_keys, load_run, record_seed_episode  # noqa: E402
from cnap_jax.training.checkpoints import CheckpointError  # noqa: E402


@dataclasses.dataclass(frozen=True)
class EvaluateArgs:
    """Evaluate a trained run folder; optionally record one episode as a video or a frame strip."""

    run_dir: tyro.conf.Positional[Path]
    """A run folder written by python -m cnap_jax.train (its newest good checkpoint is used)."""
    episodes: int = 100
    """Evaluation episodes per seed."""
    sampled: bool = False
    """Sample actions from the policy instead of taking each dimension's most likely bin."""
    video: Path | None = None
    """Write an MP4 of one episode of the first seed here."""
    frames: Path | None = None
    """Write 8 frames of that episode side by side here (PNG)."""
    fps: int = 30
    """Frames per second of the video."""
    width: int = 320
    """Frame width in pixels."""
    height: int = 240
    """Frame height in pixels."""
    debug: bool = False
    """Show the full traceback of a failure instead of its one-sentence description."""


def _load_run(run_dir: Path) -> TrainedRun:
    """`load_run`, with each of its warnings (a newer checkpoint that is unusable) on one line."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = load_run(run_dir)
    for warning in caught:
        print(f"warning: {warning.message}", file=sys.stderr)
    return run


def _record(run: TrainedRun, args: EvaluateArgs) -> None:
    """Records one episode of the first seed and writes the video and frames `args` asks for."""
    states, episode_return = record_seed_episode(run, greedy=not args.sampled)
    frames = rendering.episode_frames(run.config.env, states, args.width, args.height)
    print(f"recorded one {'sampled' if args.sampled else 'greedy'} episode of seed 0: {len(frames)} frames, return {episode_return:.2f}")
    if args.video is not None:
        args.video.parent.mkdir(parents=True, exist_ok=True)
        rendering.write_video(frames, args.video, args.fps)
        print(f"wrote {args.video}")
    if args.frames is not None:
        args.frames.parent.mkdir(parents=True, exist_ok=True)
        rendering.write_frame_strip(frames, args.frames, episode_return=episode_return)
        print(f"wrote {args.frames}")


def evaluate_run(args: EvaluateArgs) -> None:
    """Evaluates `args.run_dir` and prints its returns, then records what `args` asks for."""
    run = _load_run(args.run_dir)
    config = run.config
    if args.video is not None or args.frames is not None:
        rendering.check_drawable(config.env)  # Before the evaluation, which it would otherwise follow.
    mode = "sampled" if args.sampled else "greedy"
    print(f"{run.run_dir}: {config.env}, agent {config.agent.kind}, checkpoint {run.step} of {config.ppo.num_updates} updates")
    env = make_env(config.env, args.episodes, config.episode_length)
    returns = evaluate_seeds(
        run.trainer.agent, run.params, run.obs_stats, eval_keys(config), env=env, config=config, modes=(mode,),
        show_progress=True,
    )[mode]
    print("\n".join(format_summaries(config, mode, returns)))
    if args.video is not None or args.frames is not None:
        _record(run, args)


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(EvaluateArgs, args=argv, prog="python -m cnap_jax.evaluate")
    for flag, value in (("episodes", args.episodes), ("width", args.width), ("height", args.height), ("fps", args.fps)):
        if value < 1:
            print(f"error: {flag} must be positive; got {value}.", file=sys.stderr)
            return 2
    try:
        for flag, path, example, formats in (
            ("--video", args.video, "episode.mp4", rendering.VIDEO_FORMATS),
            ("--frames", args.frames, "frames.png", rendering.FRAME_STRIP_FORMATS),
        ):
            if path is not None:
                check_writable_file(path, flag, example, formats)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    with quiet_library_noise(args.debug), sigterm_raises():
        try:
            evaluate_run(args)
        except (CheckpointError, ConfigError, ExecutorLoadError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        except rendering.RenderingUnavailable as error:
            print(f"error: {error}", file=sys.stderr)
            return 3
        except (KeyboardInterrupt, Terminated) as stop:
            stopped, exit_code = stopped_by(stop)
            print(f"{stopped}; the evaluation writes nothing but what it prints, and the run folder is as it was.", file=sys.stderr)
            return exit_code
        except Exception as error:  # noqa: BLE001 - report() re-raises what it cannot put in a sentence.
            return report(error, args.debug)
    return 0


def run() -> NoReturn:
    """The `cnap-evaluate` command: `main` on the command line's arguments, then the process ends with its exit code."""
    exit_process(main())


if __name__ == "__main__":
    run()
