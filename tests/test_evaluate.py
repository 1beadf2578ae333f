import json
import os
import shutil
import subprocess
import sys
import warnings

import jax
import jax.numpy as jnp
import matplotlib.image
import numpy as np
import pytest

from cnap_jax import evaluate
from cnap_jax.agents import distributions
from cnap_jax.agents.discretization import bins_to_actions
from cnap_jax.config import AgentConfig, TrainConfig
from cnap_jax.runs import rendering
from cnap_jax.runs.episodes import act, format_summaries
from cnap_jax.runs.run_folder import load_policy, load_run
from cnap_jax.training import checkpoints
from cnap_jax.training.normalization import normalize_observations
from tiny_runs import TINY_ARGS, problem_lines, reference_run, xla_cache_env


def raw_observations(count: int) -> jax.Array:
    """MountainCar observations (position, velocity) spread over the state space."""
    key_position, key_velocity = jax.random.split(jax.random.PRNGKey(7))
    return jnp.stack(
        [
            jax.random.uniform(key_position, (count,), minval=-1.2, maxval=0.6),
            jax.random.uniform(key_velocity, (count,), minval=-0.07, maxval=0.07),
        ],
        axis=1,
    )


@pytest.mark.parametrize("seed_index", [0, 1])
def test_load_policy_acts_as_the_training_time_policy(tmp_path_factory, seed_index):
    reference = reference_run(tmp_path_factory)
    trainer, config = reference.trainer, reference.trainer.config
    params, obs_stats = jax.tree.map(lambda leaf: leaf[seed_index], (reference.states.params, reference.states.obs_stats))
    obs = raw_observations(16)
    key = jax.random.PRNGKey(3)

    # What the rollout computes, jitted as there: normalize with the running statistics, apply,
    # take each dimension's most likely bin, map bins to actions.
    @jax.jit
    def training_time_greedy(obs, key):
        normalized = normalize_observations(obs_stats, obs, config.normalization)
        output = jax.vmap(trainer.agent.apply, in_axes=(None, 0, 0))(params, normalized, jax.random.split(key, len(obs)))
        spec = trainer.env.action_spec
        return bins_to_actions(jax.vmap(distributions.mode)(output.logits), spec.low, spec.high, config.agent.num_bins)

    greedy = training_time_greedy(obs, key)

    policy = load_policy(reference.run_dir, seed_index=seed_index)
    np.testing.assert_array_equal(policy(obs, key), greedy)
    np.testing.assert_array_equal(policy(obs[3], key), greedy[3])
    assert len(np.unique(np.asarray(greedy))) > 1, "a policy that does one thing everywhere tests little"

    sampled = load_policy(reference.run_dir, seed_index=seed_index, greedy=False)
    expected = jax.jit(
        lambda obs, key: act(trainer.agent, params, obs_stats, obs, key, env=trainer.env, config=config, greedy=False)
    )(obs, key)
    np.testing.assert_array_equal(sampled(obs, key), expected)


def test_load_policy_rejects_a_seed_the_run_does_not_have(tmp_path_factory):
    with pytest.raises(ValueError, match=r"seed_index must lie in \[0, 2\)"):
        load_policy(reference_run(tmp_path_factory).run_dir, seed_index=2)


def test_evaluate_cli_reproduces_the_run_s_evaluation_and_draws_frames(tmp_path_factory, tmp_path, capsys):
    run_dir = reference_run(tmp_path_factory).run_dir
    strip = tmp_path / "frames.png"
    capsys.readouterr()
    assert evaluate.main([str(run_dir), "--episodes", "5", "--frames", str(strip)]) == 0
    printed = capsys.readouterr().out
    # Same evaluation keys and episode count as the training run's final evaluation.
    greedy = json.loads((run_dir / "eval.json").read_text())["greedy"]
    assert f"eval/greedy_return: {greedy['mean']:.2f} +- {greedy['std']:.2f} over 5 episodes x 2 seed(s)" in printed
    image = matplotlib.image.imread(strip)
    assert image.shape[:2] == (240, 8 * 320 + 7 * 4)
    frames = [image[:, i * 324 : i * 324 + 320, :3] for i in range(8)]
    assert not np.array_equal(frames[0], frames[-1]), "the car should move during the episode"


def test_evaluate_cli_writes_a_video(tmp_path_factory, tmp_path, capsys):
    imageio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    video = tmp_path / "episode.mp4"
    capsys.readouterr()
    assert evaluate.main([str(reference_run(tmp_path_factory).run_dir), "--episodes", "1", "--video", str(video)]) == 0
    printed = capsys.readouterr().out
    num_frames = int(printed.split("recorded one greedy episode of seed 0: ")[1].split(" frames")[0])
    reader = imageio.get_reader(video)
    assert reader.count_frames() == num_frames
    assert reader.get_meta_data()["size"] == (320, 240)


def test_evaluate_cli_on_a_folder_without_checkpoints(tmp_path, capsys):
    assert evaluate.main([str(tmp_path)]) == 2
    assert "has no checkpoints/ folder" in capsys.readouterr().err


RENDER_SCRIPT = """
import sys
from cnap_jax.runs import rendering
backend = rendering.select_gl_backend()
import numpy as np
env_name, root_x = sys.argv[1], float(sys.argv[2])
model = rendering.mujoco_model(env_name)
qpos = np.stack([model.qpos0, model.qpos0 + 0.5])
qpos[:, 0] += root_x
try:
    frames = rendering.mujoco_frames(env_name, qpos, 64, 48)
except rendering.RenderingUnavailable as error:
    print("UNAVAILABLE", error)
else:
    np.save("frames.npy", frames)
    print("RENDERED with", backend)
"""


def render_in_fresh_process(tmp_path, env_name: str, root_x: float = 0.0) -> np.ndarray:
    """Frames `[2, 48, 64, 3]` of qpos0 and qpos0 + 0.5, moved by `root_x` along qpos[0]; skips without OpenGL."""
    # A fresh process: MuJoCo reads MUJOCO_GL when it is first imported, and this one has imported it.
    env = {name: value for name, value in os.environ.items() if name != "MUJOCO_GL"}
    result = subprocess.run(
        [sys.executable, "-c", RENDER_SCRIPT, env_name, str(root_x)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr
    if "UNAVAILABLE" in result.stdout:
        assert "EGL" in result.stdout and "OSMesa" in result.stdout
        pytest.skip(f"no headless OpenGL here: {result.stdout.strip()}")
    return np.load(tmp_path / "frames.npy")


def test_mujoco_renders_headless_or_says_why(tmp_path):
    frames = render_in_fresh_process(tmp_path, "swimmer")
    assert frames.shape == (2, 48, 64, 3) and frames.dtype == np.uint8
    assert frames[0].std() > 10, "a blank frame"
    assert np.abs(frames[0].astype(int) - frames[1]).mean() > 1, "moving the joints should change the picture"


def test_the_floor_is_drawn_under_a_runner_far_from_the_start(tmp_path):
    # 80 m out, beyond brax's 40 m floor plane; the checkerboard should still fill the frame's bottom.
    frames = render_in_fresh_process(tmp_path, "halfcheetah", root_x=80.0)
    assert frames[0, 36:].std() > 40, "no floor under the half-cheetah"


@pytest.mark.slow
def test_evaluate_cli_renders_a_mujoco_run(tmp_path):
    env = xla_cache_env(tmp_path / "xla_cache")
    args = [*TINY_ARGS[TINY_ARGS.index("--seeds"):], "--env", "swimmer", "--out", str(tmp_path), "--name", "swimmer"]
    trained = subprocess.run([sys.executable, "-m", "cnap_jax.train", *args], env=env, capture_output=True, text=True, timeout=900)
    assert trained.returncode == 0, trained.stderr
    strip = tmp_path / "swimmer.png"
    result = subprocess.run(
        [sys.executable, "-m", "cnap_jax.evaluate", str(tmp_path / "swimmer"), "--episodes", "2", "--frames", str(strip)],
        env=env, capture_output=True, text=True, timeout=600,
    )
    if result.returncode == 3 and "MuJoCo cannot render here" in result.stderr:
        pytest.skip(result.stderr.strip())
    assert result.returncode == 0, result.stderr
    assert "eval/greedy_return:" in result.stdout
    assert matplotlib.image.imread(strip).shape[:2] == (240, 8 * 320 + 7 * 4)


def test_summaries_split_a_lanes_run_by_sampler():
    lanes = TrainConfig(agent=AgentConfig(kind="cnap", lane_samplers=("manual_gaussian", "uniform")), num_seeds=4)
    returns = np.array([[1.0, 1.0], [1.0, 1.0], [3.0, 3.0], [3.0, 3.0]])
    overall, first, second = format_summaries(lanes, "greedy", returns)
    assert overall.startswith("eval/greedy_return: 2.00 +- 1.00 over 2 episodes x 4 seed(s)")
    assert first.startswith("manual_gaussian: eval/greedy_return: 1.00 +- 0.00 over 2 episodes x 2 seed(s)")
    assert second.startswith("uniform: eval/greedy_return: 3.00 +- 0.00 over 2 episodes x 2 seed(s)")
    assert format_summaries(TrainConfig(num_seeds=4), "greedy", returns) == [overall]


def test_readers_pass_over_a_checkpoint_that_rotation_removes_while_it_is_read(tmp_path, tmp_path_factory, monkeypatch):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run(tmp_path_factory).run_dir, run_dir)
    newest = max(int(path.name) for path in (run_dir / "checkpoints").iterdir())
    read = checkpoints._restore_step
    listed_once = []

    def listing_raced(*args):
        if not listed_once:
            listed_once.append(True)
            raise FileNotFoundError(f"{run_dir}/checkpoints/{newest - 6}")
        return listing(*args)

    def rotated_while_read(manager, step, *args):
        if step == newest:
            shutil.rmtree(run_dir / "checkpoints" / str(step))
        return read(manager, step, *args)

    listing = checkpoints._restore_newest_usable
    monkeypatch.setattr(checkpoints, "_restore_newest_usable", listing_raced)
    monkeypatch.setattr(checkpoints, "_restore_step", rotated_while_read)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # A removed step is not an unusable one.
        run = load_run(run_dir)
        load_policy(run_dir)
    assert run.step == newest - 2


def test_evaluate_falls_back_to_the_final_params_without_checkpoints(tmp_path, tmp_path_factory, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run(tmp_path_factory).run_dir, run_dir)
    shutil.rmtree(run_dir / "checkpoints")
    capsys.readouterr()
    assert evaluate.main([str(run_dir), "--episodes", "5"]) == 0
    greedy = json.loads((run_dir / "eval.json").read_text())["greedy"]
    assert f"eval/greedy_return: {greedy['mean']:.2f} +- {greedy['std']:.2f} over 5 episodes x 2 seed(s)" in capsys.readouterr().out


def test_frame_strips_label_each_frame_with_its_step_and_the_last_with_the_return():
    still = rendering.mountaincar_frames(np.full(20, -0.5), 320, 240)  # A car that does not move.
    strip = rendering.frame_strip(still, episode_return=-3.0)
    assert strip.shape == (240, 8 * 320 + 7 * 4, 3)
    frames = [strip[:, i * 324 : i * 324 + 320] for i in range(8)]
    assert all(not np.array_equal(frames[i], frames[i + 1]) for i in range(7)), "the labels tell the frames apart"
    assert np.array_equal(frames[0][60:], still[0][60:]), "the label stays in the top corner"


def test_evaluate_warns_about_a_corrupt_checkpoint_in_one_line(tmp_path, tmp_path_factory, capfd):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run(tmp_path_factory).run_dir, run_dir)
    newest = max(int(path.name) for path in (run_dir / "checkpoints").iterdir())
    (run_dir / "checkpoints" / str(newest) / "meta" / "metadata").write_text('{"update": ')
    capfd.readouterr()
    assert evaluate.main([str(run_dir), "--episodes", "1"]) == 0
    captured = capfd.readouterr()
    assert problem_lines(captured.err) == [f"warning: {run_dir}: checkpoint {newest} is unusable (JSONDecodeError: Expecting value: line 1 column 12 (char 11)); using {newest - 2}."]
    assert f"checkpoint {newest - 2} of " in captured.out


def test_evaluate_says_in_one_sentence_that_its_frames_cannot_be_written(tmp_path_factory, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    strip = tmp_path / "file" / "frames.png"
    assert evaluate.main([str(reference_run(tmp_path_factory).run_dir), "--episodes", "1", "--frames", str(strip)]) == 1
    assert problem_lines(capsys.readouterr().err) == [f"error: {strip}: a part of this path is a file, not a folder."]
