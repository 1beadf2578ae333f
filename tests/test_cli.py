"""What the commands show a user around their work: their names, a quiet start, durations, defaults."""

import ast
import contextlib
import dataclasses
import errno
import inspect
import io
import json
import shutil
import subprocess
import sys
from types import SimpleNamespace

import pytest
import tyro

from cnap_jax import cli, evaluate, plot
from cnap_jax import config as config_module
from cnap_jax.agents.samplers import SAMPLERS
from cnap_jax.config import ConfigError, preset
from cnap_jax.runs.folder import RunFolder
from tiny_runs import NUM_UPDATES, TINY_ARGS, folder_snapshot


@pytest.mark.parametrize("module", [cli, evaluate, plot], ids=["train", "evaluate", "plot"])
def test_commands_name_themselves_as_they_are_run(module, capsys):
    with pytest.raises(SystemExit):
        module.main(["--help"])
    name = "train" if module is cli else module.__name__.split(".")[-1]
    assert f"usage: python -m cnap_jax.{name} " in capsys.readouterr().out


def test_importing_the_commands_prints_nothing():
    imported = subprocess.run([sys.executable, "-c", "import cnap_jax.cli, cnap_jax.evaluate"], capture_output=True, text=True)
    assert (imported.stdout, imported.stderr) == ("", "")


def test_the_ablation_flags_reach_the_config_and_cnap_only_ones_are_refused_for_ppo():
    args = ["--env", "mountaincar", "--agent", "cnap", "--planning", "zeroed", "--policy-head-init", "pytorch",
            "--executor", "cartpole_tree", "--preset", "authors"]
    config = cli.config_from_args(tyro.cli(cli.TrainArgs, args=args))
    assert (config.agent.planning, config.agent.policy_head_init, config.agent.executor) == ("zeroed", "pytorch", "cartpole_tree")
    assert config == dataclasses.replace(
        preset("mountaincar", "authors"), agent=dataclasses.replace(
            preset("mountaincar", "authors").agent, kind="cnap", planning="zeroed", executor="cartpole_tree"))
    with pytest.raises(ConfigError, match="agent.planning only applies to the cnap agent; drop it or"):
        cli.config_from_args(tyro.cli(cli.TrainArgs, args=["--env", "mountaincar", "--planning", "none"]))


def field_docstrings(module, class_name: str) -> dict[str, str]:
    """The docstring under each field of a dataclass, read from its module's source."""
    (node,) = [node for node in ast.walk(ast.parse(inspect.getsource(module))) if isinstance(node, ast.ClassDef) and node.name == class_name]
    return {
        field.target.id: text.value.value for field, text in zip(node.body, node.body[1:])
        if isinstance(field, ast.AnnAssign) and isinstance(text, ast.Expr) and isinstance(text.value, ast.Constant)
    }


def test_every_cnap_flag_is_refused_for_ppo():
    """A flag of the CLI that sets a CNAP field must be in CNAP_ONLY_FIELDS, or --agent ppo would take it silently."""
    flags = [name for name, text in field_docstrings(cli, "TrainArgs").items() if text.startswith("CNAP")]
    agent_docs = field_docstrings(config_module, "AgentConfig")
    assert all(agent_docs[name].startswith("CNAP:") for name in cli.CNAP_ONLY_FIELDS)
    assert len(flags) == len(cli.CNAP_ONLY_FIELDS), f"the CNAP flags {flags} against CNAP_ONLY_FIELDS {cli.CNAP_ONLY_FIELDS}"


def test_a_relative_executor_path_is_kept_absolute_so_the_run_resumes_from_any_folder(tmp_path, monkeypatch):
    (tmp_path / "my_executor").mkdir()
    (tmp_path / "my_executor" / "manifest.json").write_text("{}")
    monkeypatch.chdir(tmp_path)
    args = ["--env", "mountaincar", "--agent", "cnap", "--executor", "my_executor"]
    assert cli.config_from_args(tyro.cli(cli.TrainArgs, args=args)).agent.executor == str(tmp_path / "my_executor")
    shipped = ["--env", "mountaincar", "--agent", "cnap", "--executor", "binary"]
    assert cli.config_from_args(tyro.cli(cli.TrainArgs, args=shipped)).agent.executor == "binary"


def test_the_header_says_how_total_steps_was_rounded_and_that_paper_mujoco_is_long_on_a_cpu(capsys):
    config = preset("humanoid", "paper")
    cli._print_header(SimpleNamespace(config=config), cli.TrainArgs(env="humanoid"))
    header, note = capsys.readouterr().out.splitlines()
    assert header.endswith("(999,424 steps), 11 bins, 1 cpu device(s) (total_steps 1,000,000 rounded down to 999,424: whole rollouts of 1 envs x 2048 steps)")
    assert note.startswith("note: humanoid with one environment at a time (the paper's preset) is a long run on a CPU (")
    assert note.endswith("on a GPU, --preset fast trains 2048 environments at once.")
    cli._print_header(SimpleNamespace(config=preset("mountaincar", "paper")), cli.TrainArgs(env="mountaincar"))
    assert "rounded" not in capsys.readouterr().out


def test_training_command_help_names_every_sampler():
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), pytest.raises(SystemExit):
        cli.main(["--help"])
    help_text = printed.getvalue()
    assert "--sampler" in help_text
    assert [name for name in SAMPLERS if name not in help_text] == []


def test_resuming_a_finished_run_says_so_and_changes_nothing(tmp_path, reference_run, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    before = folder_snapshot(run_dir)
    capsys.readouterr()
    assert cli.main(["--resume", str(run_dir)]) == 0
    assert capsys.readouterr().out.endswith(
        f"{run_dir} has finished all {NUM_UPDATES} updates and its eval.json is left as it is; evaluate it again with: "
        f"python -m cnap_jax.evaluate {run_dir} --episodes 5\n"
    )
    assert folder_snapshot(run_dir) == before


@pytest.mark.slow  # About 2 minutes on a 2-core CPU.
def test_cli_finishes_on_humanoid_with_two_seeds(tmp_path):
    """Seed-vmapped MJX programs once hung on the 2-core CPU at their first host copy; the
    cause was the batched QR of the orthogonal initializer (`cnap_jax.networks.orthogonal`)."""
    command = [
        sys.executable, "-m", "cnap_jax.train", "--env", "humanoid", "--preset", "paper", "--seeds", "2",
        "--num-envs", "32", "--unroll-length", "4", "--epochs", "1", "--minibatches", "2", "--total-steps", "256",
        "--episode-length", "20", "--eval-episodes", "1", "--out", str(tmp_path), "--name", "humanoid",
    ]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-2000:]
    assert json.loads((tmp_path / "humanoid" / "eval.json").read_text())["greedy"]["episodes"] == 2


@pytest.mark.parametrize("checkpoints_folder", [True, False], ids=["empty-checkpoints", "before-checkpoints"])
def test_a_run_killed_before_its_first_checkpoint_is_started_anew_under_its_name(tmp_path, reference_run, capsys, checkpoints_folder):
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True) if checkpoints_folder else run_dir.mkdir()
    for name in ("config.json", "processes.jsonl"):
        shutil.copy(reference_run.run_dir / name, run_dir / name)
    capsys.readouterr()
    assert cli.main(["--resume", str(run_dir)]) == 2
    assert "stopped before its first checkpoint" in capsys.readouterr().err
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run"]) == 0
    assert f"note: {run_dir} holds a run that stopped before its first checkpoint; it is started anew." in capsys.readouterr().out
    assert len((run_dir / "processes.jsonl").read_text().splitlines()) == 1, "the killed process's line went with it"


def test_a_run_killed_as_it_began_is_started_anew_under_its_name(tmp_path, capsys):
    """Killed where SIGKILL can come: after the run opened its log and TensorBoard, before update 0's checkpoint."""
    kill = (
        "import os, sys; from cnap_jax import cli; from cnap_jax.runs import training_run; "
        "training_run._initial_states = lambda *args: os._exit(137); "
        f"cli.main({[*TINY_ARGS, '--out', str(tmp_path), '--name', 'run']!r})"
    )
    assert subprocess.run([sys.executable, "-c", kill], capture_output=True, timeout=600).returncode == 137
    run_dir = tmp_path / "run"
    assert {"config.json", "metrics.csv", "tensorboard"} <= {path.name for path in run_dir.iterdir()}
    capsys.readouterr()
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run"]) == 0
    assert f"note: {run_dir} holds a run that stopped before its first checkpoint; it is started anew." in capsys.readouterr().out


@pytest.mark.parametrize("foreign", ["another program's config", "other files beside"])
def test_a_new_run_refuses_a_folder_of_other_files_that_holds_a_config_json(tmp_path, reference_run, capsys, foreign):
    run_dir = tmp_path / "run"
    (run_dir / "data").mkdir(parents=True)
    (run_dir / "data" / "kept.txt").write_text("kept")
    if foreign == "another program's config":
        (run_dir / "config.json").write_text('{"model_type": "bert"}')
        shutil.rmtree(run_dir / "data")
    else:
        shutil.copy(reference_run.run_dir / "config.json", run_dir / "config.json")
    before = folder_snapshot(run_dir)
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run"]) == 2
    assert f"{run_dir} exists and is not empty; choose another --name or --out." in capsys.readouterr().err
    assert folder_snapshot(run_dir) == before


def test_a_failure_after_the_evaluation_leaves_a_run_that_resume_finishes(tmp_path, monkeypatch, capsys):
    def full_disk(*_):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run" / "params"))

    monkeypatch.setattr(RunFolder, "export_params", full_disk)
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run"]) == 1
    assert not (tmp_path / "run" / "eval.json").exists(), "eval.json marks a finished run: it comes last"
    monkeypatch.undo()
    assert cli.main(["--resume", str(tmp_path / "run")]) == 0
    assert (tmp_path / "run" / "eval.json").exists() and (tmp_path / "run" / "params").is_dir()


def test_plot_refuses_a_folder_as_its_image_before_reading_runs(tmp_path, capsys):
    assert plot.main([str(tmp_path), "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == f"error: --out {tmp_path} is a folder; name the file to write, e.g. --out {tmp_path / 'learning_curves.png'}.\n"


def test_a_finished_run_without_checkpoints_is_not_cleared_by_a_new_run_of_its_name(tmp_path, reference_run, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    shutil.rmtree(run_dir / "checkpoints")
    before = folder_snapshot(run_dir)
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run"]) == 2
    assert capsys.readouterr().err == f"error: {run_dir} exists and is not empty; choose another --name or --out.\n"
    assert folder_snapshot(run_dir) == before
