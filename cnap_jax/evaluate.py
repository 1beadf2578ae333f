"""`python -m cnap_jax.evaluate RUN_DIR`: the return of a trained run, and a video or frames of an episode.

Prints mean +- std of the undiscounted return over `--episodes` episodes of every seed (with
the same evaluation keys as training's final evaluation, so the same number of episodes
reproduces its `eval.json`), and with `--video` or `--frames` records one episode of the
first seed and writes it as an MP4 or as a strip of 8 frames.
"""

from __future__ import annotations

from cnap_jax import rendering

# Before anything imports mujoco, which reads MUJOCO_GL once.
rendering.select_gl_backend()

import dataclasses  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import tyro  # noqa: E402

from cnap_jax.checkpointing import CheckpointError  # noqa: E402
from cnap_jax.envs import make_env  # noqa: E402
from cnap_jax.evaluation import evaluate_seeds, format_summaries  # noqa: E402
from cnap_jax.runs import eval_keys, load_run, record_seed_episode  # noqa: E402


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


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(EvaluateArgs, args=argv)
    if args.episodes < 1:
        print(f"error: episodes must be positive; got {args.episodes}.", file=sys.stderr)
        return 2
    try:
        run = load_run(args.run_dir)
    except CheckpointError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    config, agent = run.config, run.trainer.agent
    mode = "sampled" if args.sampled else "greedy"
    print(f"{run.run_dir}: {config.env}, agent {config.agent.kind}, checkpoint {run.step} of {config.ppo.num_updates} updates")
    env = make_env(config.env, args.episodes, config.episode_length)
    keys = eval_keys(config)
    returns = evaluate_seeds(
        agent, run.params, run.obs_stats, keys, env=env, config=config, modes=(mode,), show_progress=True
    )[mode]
    print("\n".join(format_summaries(config, mode, returns)))

    if args.video is None and args.frames is None:
        return 0
    states, episode_return = record_seed_episode(run, greedy=not args.sampled)
    try:
        frames = rendering.episode_frames(config.env, states, args.width, args.height)
        print(f"recorded one {mode} episode of seed 0: {len(frames)} frames, return {episode_return:.2f}")
        if args.video is not None:
            rendering.write_video(frames, args.video, args.fps)
            print(f"wrote {args.video}")
        if args.frames is not None:
            rendering.write_frame_strip(frames, args.frames)
            print(f"wrote {args.frames}")
    except rendering.RenderingUnavailable as error:
        print(f"error: {error}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
