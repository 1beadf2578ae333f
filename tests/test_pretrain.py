"""The executor's pre-training command: a short run, the executor it writes, and the shipped executors' metrics."""

import contextlib
import io
import os
import shlex
import shutil
import signal
import time

import jax
import numpy as np
import pytest

from cnap_jax.config import ConfigError
from cnap_jax.executors import SHIPPED_EXECUTORS
from cnap_jax.gnn_executor.imitation import PretrainConfig, evaluate, held_out_graphs, summarize
from cnap_jax.gnn_executor.processor import init_executor
from cnap_jax.gnn_executor.storage import ExecutorLoadError, load_executor, restore_executor, save_executor
from cnap_jax.gnn_executor.value_iteration import value_iteration
from cnap_jax.pretrain import command, main

TINY = dict(
    num_states=8,
    num_actions=3,
    vi_steps=15,
    hidden=16,
    train_steps=200,
    graphs_per_batch=8,
    samples_per_graph=8,
    updates_per_call=50,
    eval_graphs=8,
)


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """A tiny executor written by the command's main(), with what it printed."""
    root = tmp_path_factory.mktemp("executors")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        manifest = main(PretrainConfig(**TINY, out=root / "erdos_renyi"))
    return root, manifest, printed.getvalue()


def test_short_pretraining_lowers_the_loss_and_beats_a_constant(pretrained):
    root, manifest, printed = pretrained
    losses = manifest["train_losses"]
    assert len(losses) == TINY["train_steps"] // TINY["updates_per_call"]
    assert losses[-1] < losses[0] / 10
    assert "pretraining wall time:" in printed

    params, _ = restore_executor("erdos_renyi", root)
    config = PretrainConfig(**TINY)
    graphs = held_out_graphs(config)
    metrics = evaluate(params, graphs, config.vi_steps)
    exact, _ = jax.jit(jax.vmap(lambda graph: value_iteration(graph, config.vi_steps)))(graphs)
    constant_mse = np.var(np.asarray(exact[:, 1:]))  # the best constant: the mean value
    assert np.mean(metrics["teacher_forced"]["mse"]) < constant_mse / 10
    assert metrics["teacher_forced"]["accuracy"][-1] > 0.8


def test_main_writes_an_executor_that_reproduces_its_metrics(pretrained):
    root, manifest, _ = pretrained
    for key in ("graph_type", "num_states", "num_actions", "hidden", "train_steps", "jax_version", "held_out"):
        assert key in manifest
    processor, loaded_manifest = load_executor("erdos_renyi", root=root)
    assert loaded_manifest == manifest and "layer_norm" in processor["params"]
    assert_reproduces_manifest_metrics("erdos_renyi", root)


def assert_reproduces_manifest_metrics(name, root=None):
    params, manifest = restore_executor(name, root)
    config = PretrainConfig(**{**manifest["config"], "out": None})
    metrics = summarize(evaluate(params, held_out_graphs(config), config.vi_steps, config.vi_tolerance))
    for mode, expected in manifest["held_out"]["metrics"].items():
        for metric, value in expected.items():
            # Exact on the machine that wrote it; others may round differently, which
            # may flip the greedy action of a state or two.
            tolerance = {"atol": 0.004} if "accuracy" in metric else {"rtol": 0.05}
            np.testing.assert_allclose(metrics[mode][metric], value, err_msg=f"{mode} {metric}", **tolerance)


# cartpole_tree's one fixed MDP is large: its own test below is marked slow.
@pytest.mark.parametrize("name", [name for name, spec in SHIPPED_EXECUTORS.items() if not spec.fixed_mdp])
def test_shipped_executor_reproduces_its_manifest_metrics(name):
    assert_reproduces_manifest_metrics(name)


def test_cartpole_tree_pretraining_takes_the_tree_s_size_and_ships_its_executor():
    config = PretrainConfig(graph="cartpole_tree")
    assert (config.states, config.actions) == (1679, 2)
    with pytest.raises(ConfigError, match="num_actions"):
        PretrainConfig(graph="cartpole_tree", num_actions=3)
    processor, manifest = load_executor("cartpole_tree")
    assert (manifest["graph_type"], manifest["num_states"], manifest["hidden"]) == ("cartpole_tree", 1679, 50)
    assert "layer_norm" in processor["params"]


@pytest.mark.slow  # 32 rollouts over the 1679-state tree.
def test_cartpole_tree_executor_reproduces_its_manifest_metrics():
    assert_reproduces_manifest_metrics("cartpole_tree")


def test_an_output_folder_that_cannot_be_written_is_refused_before_training(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert command(["--out", str(blocker / "executor")]) == 2
    assert capsys.readouterr().err == f"error: --out {blocker / 'executor'}: {blocker} is a file, not a folder; choose another --out.\n"
    assert not list(tmp_path.glob("**/manifest.json"))


def test_an_executor_in_the_output_folder_is_kept_unless_replace_is_given(pretrained, tmp_path, capsys):
    root, manifest, _ = pretrained
    out = tmp_path / "erdos_renyi"
    shutil.copytree(root / "erdos_renyi", out)
    assert command(["--out", str(out)]) == 2
    assert capsys.readouterr().err == (f"error: {out} already holds an executor, which the runs trained with it read; "
                                       "choose another --out, or pass --replace (those runs will then refuse to resume or evaluate).\n")
    assert load_executor("erdos_renyi", tmp_path)[1] == manifest
    tiny = [f"--{name.replace('_', '-')}={value}" for name, value in TINY.items()]
    assert command([*tiny, "--seed", "1", "--out", str(out), "--replace"]) == 0
    replaced = load_executor("erdos_renyi", tmp_path)[1]
    assert replaced["params_sha256"] != manifest["params_sha256"] and replaced["config"]["seed"] == 1 and "replace" not in replaced["config"]
    # The command that rebuilds it, from its settings (not this process's argv, which is pytest's).
    flags = [part for name, value in TINY.items() for part in (f"--{name.replace('_', '-')}", str(value))]  # In the fields' order.
    assert replaced["command"] == shlex.join(["python", "-m", "cnap_jax.pretrain", "--graph", "erdos_renyi", "--seed", "1", *flags])


def test_files_that_are_not_an_executor_are_kept_unless_replace_is_given(tmp_path, capsys):
    out = tmp_path / "models"
    (out / "checkpoint").mkdir(parents=True)
    (out / "checkpoint" / "model.ckpt").write_text("kept")
    (out / "manifest.json").write_text('{"my": "manifest"}')
    assert command(["--out", str(out)]) == 2
    assert capsys.readouterr().err == (f"error: {out} holds checkpoint/ and manifest.json, which do not read as an executor "
                                       "and would be overwritten by saving one there; choose another --out, or pass --replace to overwrite them.\n")
    assert (out / "checkpoint" / "model.ckpt").read_text() == "kept" and (out / "manifest.json").read_text() == '{"my": "manifest"}'


def test_the_rebuild_command_of_a_corrupt_executor_rebuilds_it(tmp_path, capsys):
    tiny = [f"--{name.replace('_', '-')}={value}" for name, value in TINY.items()]
    save_executor(tmp_path / "mine", init_executor(jax.random.key(0), 8),
                  {"hidden": 8, "command": shlex.join(["python", "-m", "cnap_jax.pretrain", "--graph", "erdos_renyi", *tiny])})
    for path in (tmp_path / "mine" / "checkpoint").rglob("*"):
        if path.is_file():
            path.write_bytes(b"not a checkpoint")
    with pytest.raises(ExecutorLoadError) as error:
        load_executor("mine", tmp_path)
    rebuild = shlex.split(str(error.value).split("`")[1])
    assert rebuild[:3] == ["python", "-m", "cnap_jax.pretrain"] and rebuild[-1] == "--replace"
    assert command(rebuild[3:]) == 0, capsys.readouterr().err
    assert load_executor("mine", tmp_path)[1]["config"]["seed"] == 0


def test_invalid_settings_are_refused_in_one_sentence(tmp_path, capsys):
    assert command(["--train-steps", "10", "--out", str(tmp_path / "executor")]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and error.count("\n") == 1 and "Traceback" not in error
    assert not (tmp_path / "executor").exists()


@pytest.mark.parametrize("flag", ["--learning-rate=inf", "--input-noise=nan", "--vi-tolerance=nan"])
def test_a_non_finite_setting_is_refused(tmp_path, capsys, flag):
    assert command([flag, "--out", str(tmp_path / "executor")]) == 2
    assert "finite" in capsys.readouterr().err
    assert not (tmp_path / "executor").exists()


def test_a_diverged_pretraining_saves_nothing_and_keeps_the_executor_it_was_to_replace(pretrained, tmp_path, monkeypatch, capsys):
    root, manifest, _ = pretrained
    out = tmp_path / "erdos_renyi"
    shutil.copytree(root / "erdos_renyi", out)
    monkeypatch.setattr("cnap_jax.pretrain.train", lambda config: (jax.tree.map(lambda leaf: leaf * np.nan, restore_executor("erdos_renyi", root)[0]), [np.nan]))
    assert command(["--out", str(out), "--replace"]) == 3
    assert capsys.readouterr().err == f"error: the pretraining diverged (last mean loss nan), so nothing was saved to {out}; lower --learning-rate or --input-noise.\n"
    assert load_executor("erdos_renyi", tmp_path)[1] == manifest


def test_sigterm_ends_the_pretraining_in_one_sentence(tmp_path, monkeypatch, capsys):
    def terminated_while_training(config):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # The handler raises before this ends.

    monkeypatch.setattr("cnap_jax.pretrain.main", terminated_while_training)
    previous_handler = signal.getsignal(signal.SIGTERM)
    assert command(["--out", str(tmp_path / "executor")]) == 143
    assert capsys.readouterr().err == f"stopped by SIGTERM; no executor was saved to {tmp_path / 'executor'}.\n"
    assert signal.getsignal(signal.SIGTERM) is previous_handler


@pytest.mark.parametrize("when", ["before-the-save", "after-the-save"])
def test_ctrl_c_says_whether_the_executor_was_saved(tmp_path, monkeypatch, capsys, when):
    out = tmp_path / "executor"
    save_executor(out, init_executor(jax.random.key(0), 8), {"hidden": 8, "version": "old"})

    def interrupted(config):
        if when == "after-the-save":  # As a Ctrl-C held back by the save's renames arrives.
            save_executor(config.out_dir, init_executor(jax.random.key(1), 8), {"hidden": 8, "version": "new"})
        raise KeyboardInterrupt

    monkeypatch.setattr("cnap_jax.pretrain.main", interrupted)
    assert command(["--out", str(out), "--replace"]) == 130
    if when == "after-the-save":
        assert capsys.readouterr().err == f"interrupted after the executor was saved to {out}.\n"
    else:
        assert capsys.readouterr().err == f"interrupted; no executor was saved to {out} (the executor there is unchanged).\n"
    assert restore_executor(out.name, out.parent)[1]["version"] == ("new" if when == "after-the-save" else "old")
