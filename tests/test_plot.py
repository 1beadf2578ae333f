"""`python -m cnap_jax.plot`: runs on one figure, seeds pooled, lanes runs split by sampler, refusals in one sentence."""

import dataclasses
import json
import shutil

import matplotlib.image
import numpy as np

from cnap_jax import plot
from cnap_jax.config import AgentConfig, TrainConfig
from tiny_runs import write_run


def copy_with_seed(run_dir, copy, seed: int):
    """A copy of a run folder that says it trained from base seed `seed`, as a second run of the same settings would."""
    shutil.copytree(run_dir, copy)
    config = json.loads((copy / "config.json").read_text())
    (copy / "config.json").write_text(json.dumps({**config, "seed": seed}))
    return copy


def test_plot_cli_draws_runs_on_one_figure(reference_run, tmp_path, capsys):
    run_dir = reference_run.run_dir
    second = copy_with_seed(run_dir, tmp_path / "second", seed=7)
    out = tmp_path / "curves.png"

    # Two PPO runs pool into one curve over their 2 + 2 seeds.
    assert plot.main([str(run_dir), str(second), "--out", str(out)]) == 0
    assert "PPO (4 seed(s))" in capsys.readouterr().out
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 100 and image[..., :3].std() > 0.05

    assert plot.main([str(run_dir), str(second), "--labels", "a", "b", "--metric", "loss/value", "--out", str(out)]) == 0
    assert "a (2 seed(s)), b (2 seed(s))" in capsys.readouterr().out


def test_curves_pool_seeds_and_refuse_mismatched_runs(reference_run, tmp_path, capsys):
    run_dir = reference_run.run_dir
    curves, envs = plot.curves_from_runs([run_dir, copy_with_seed(run_dir, tmp_path / "seed_7", seed=7)])
    steps, returns = curves["PPO"]
    assert envs == ["mountaincar"] and returns.shape == (4, len(steps))
    np.testing.assert_array_equal(returns[:2], returns[2:])
    # Seeds that would count twice: one folder twice, or two runs of one base seed.
    assert plot.main([str(run_dir), str(run_dir), "--labels", "a", "a"]) == 2
    assert capsys.readouterr().err == "error: a run folder is given twice; its seeds would count twice.\n"
    assert plot.main([str(run_dir), str(copy_with_seed(run_dir, tmp_path / "seed_0", seed=0))]) == 2
    assert f"{tmp_path / 'seed_0'} and another run pooled as 'PPO' share the base seed 0" in capsys.readouterr().err

    shorter = copy_with_seed(run_dir, tmp_path / "shorter", seed=8)
    lines = (shorter / "metrics.csv").read_text().splitlines(keepends=True)
    (shorter / "metrics.csv").write_text("".join(lines[:-4]))
    assert plot.main([str(run_dir), str(shorter), "--out", str(tmp_path / "x.png")]) == 2
    assert "differ in their environment steps" in capsys.readouterr().err
    assert plot.main([str(run_dir), "--labels", "a", "b"]) == 2
    assert "one label per run folder" in capsys.readouterr().err


def test_a_default_label_pools_runs_that_differ_in_their_seeds_alone(tmp_path, capsys):
    base = TrainConfig(env="humanoid", agent=AgentConfig(kind="cnap", sampler="manual_gaussian"), num_seeds=2)
    runs = {
        "seeds_0_1": base,
        "seeds_2_3": dataclasses.replace(base, seed=2, eval_episodes=5),
        "uniform": dataclasses.replace(base, seed=4, agent=AgentConfig(kind="cnap", sampler="uniform")),
        "halfcheetah": dataclasses.replace(base, seed=6, env="halfcheetah", agent=AgentConfig(kind="cnap", sampler="uniform", num_bins=5)),
    }
    for name, config in runs.items():
        write_run(tmp_path / name, config, {})
    curves, _ = plot.curves_from_runs([tmp_path / "seeds_0_1", tmp_path / "seeds_2_3"])
    assert curves["CNAP-R"][1].shape == (4, 2)
    assert plot.main([str(tmp_path / "seeds_0_1"), str(tmp_path / "uniform"), "--out", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err == (f"error: {tmp_path / 'seeds_0_1'} and {tmp_path / 'uniform'} would be pooled as 'CNAP-R' but "
                                       "differ in agent.sampler; label them apart with --labels.\n")
    assert plot.main([str(tmp_path / "uniform"), str(tmp_path / "halfcheetah"), "--out", str(tmp_path / "x.png")]) == 2
    assert "differ in agent.num_bins, env; label them apart" in capsys.readouterr().err
    assert plot.main([str(tmp_path / "seeds_0_1"), str(tmp_path / "uniform"), "--labels", "CNAP", "CNAP", "--out", str(tmp_path / "x.png")]) == 0


def test_a_lanes_run_draws_one_curve_per_sampler(tmp_path):
    samplers = ("manual_gaussian", "uniform")
    config = TrainConfig(env="humanoid", agent=AgentConfig(kind="cnap", lane_samplers=samplers), num_seeds=4)
    run_dir = tmp_path / "lanes"
    write_run(run_dir, config, {})
    write_run(tmp_path / "lanes_again", config, {})

    curves, envs = plot.curves_from_runs([run_dir, tmp_path / "lanes_again"], labels=["CNAP", "CNAP"])
    assert envs == ["humanoid"] and list(curves) == ["CNAP manual_gaussian", "CNAP uniform"]
    # Seeds 0, 1 plan with the first sampler and 2, 3 with the second; the two runs pool.
    np.testing.assert_array_equal(curves["CNAP uniform"][1], [[21, 22], [31, 32], [21, 22], [31, 32]])
    np.testing.assert_array_equal(curves["CNAP manual_gaussian"][0], [2048, 4096])


def test_plot_names_a_file_that_does_not_read_and_refuses_no_runs(reference_run, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(reference_run.run_dir, broken)
    (broken / "config.json").write_text("{not json")
    out = tmp_path / "curves.png"
    assert plot.main([str(broken), "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {broken / 'config.json'} does not read as a run folder's config.json (JSONDecodeError: ")
    assert plot.main(["--out", str(out)]) == 2
    assert capsys.readouterr().err == "error: give at least one run folder.\n"
    starting = tmp_path / "starting"
    shutil.copytree(reference_run.run_dir, starting)
    metrics = starting / "metrics.csv"
    metrics.write_text(metrics.read_text().splitlines(keepends=True)[0])  # Its header, before the first chunk's rows.
    assert plot.main([str(starting), "--out", str(out)]) == 2
    assert capsys.readouterr().err == f"error: {starting}/metrics.csv holds no logged update yet.\n"
    assert not out.exists()


def test_plot_refuses_a_format_it_cannot_write_and_metrics_it_cannot_draw(reference_run, tmp_path, capsys):
    assert plot.main([str(reference_run.run_dir), "--out", str(tmp_path / "curves")]) == 2
    assert capsys.readouterr().err.startswith(f"error: --out {tmp_path / 'curves'} has no extension, which names no format it writes (")
    out = tmp_path / "curves.png"
    assert plot.main([str(reference_run.run_dir), "--out", str(out), "--metric", "update"]) == 2
    assert capsys.readouterr().err == "error: --metric update is the update's number, not a metric; choose a column such as train/episode_return.\n"
    no_steps = tmp_path / "no_steps"
    shutil.copytree(reference_run.run_dir, no_steps)
    metrics = no_steps / "metrics.csv"
    metrics.write_text(metrics.read_text().replace("train/env_steps", "train/env_stepz", 1))
    assert plot.main([str(no_steps), "--out", str(out)]) == 2
    assert capsys.readouterr().err == f"error: {no_steps}/metrics.csv has no column 'train/env_steps'.\n"
    assert not out.exists()
