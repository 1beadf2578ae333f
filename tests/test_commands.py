"""What the commands show a user around their work: their names, a quiet start, durations, defaults."""

import dataclasses
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import pytest
import tyro

from cnap_jax import cli, evaluate, plot
from cnap_jax.config import ConfigError, preset
from cnap_jax.gnn_executor.imitation import PretrainConfig
from cnap_jax.progress import format_duration, phase
from cnap_jax.runs.run_folder import abstract_train_state
from cnap_jax.training import chunked
from cnap_jax.training.checkpoints import restore_latest
from tiny_runs import reference_run


@pytest.mark.parametrize("module", [cli, evaluate, plot], ids=["train", "evaluate", "plot"])
def test_commands_name_themselves_as_they_are_run(module, capsys):
    with pytest.raises(SystemExit):
        module.main(["--help"])
    name = "train" if module is cli else module.__name__.split(".")[-1]
    assert f"usage: python -m cnap_jax.{name} " in capsys.readouterr().out


def test_importing_the_commands_prints_nothing():
    imported = subprocess.run([sys.executable, "-c", "import cnap_jax.cli, cnap_jax.evaluate"], capture_output=True, text=True)
    assert (imported.stdout, imported.stderr) == ("", "")


def test_reading_a_run_logs_no_read_only_notice(tmp_path_factory, caplog):
    restore_latest(reference_run(tmp_path_factory).run_dir, abstract_train_state)
    assert not [record for record in caplog.records if "read only" in record.getMessage()]


def test_pretrain_writes_under_the_working_folder_unless_told_otherwise():
    assert PretrainConfig(graph="binary").out_dir == Path("executors") / "binary"
    assert PretrainConfig(out=Path("elsewhere")).out_dir == Path("elsewhere")


def test_the_ablation_flags_reach_the_config_and_cnap_only_ones_are_refused_for_ppo():
    args = ["--env", "mountaincar", "--agent", "cnap", "--planning", "zeroed", "--policy-head-init", "pytorch",
            "--executor", "cartpole_tree", "--preset", "authors"]
    config = cli.config_from_args(tyro.cli(cli.TrainArgs, args=args))
    assert (config.agent.planning, config.agent.policy_head_init, config.agent.executor) == ("zeroed", "pytorch", "cartpole_tree")
    assert config == dataclasses.replace(
        preset("mountaincar", "authors"), agent=dataclasses.replace(
            preset("mountaincar", "authors").agent, kind="cnap", planning="zeroed", executor="cartpole_tree"))
    with pytest.raises(ConfigError, match="agent.planning only apply to the cnap agent"):
        cli.config_from_args(tyro.cli(cli.TrainArgs, args=["--env", "mountaincar", "--planning", "none"]))


def test_the_header_says_how_total_steps_was_rounded_and_that_paper_mujoco_is_long_on_a_cpu(capsys):
    config = preset("humanoid", "paper")
    cli._print_header(SimpleNamespace(config=config), cli.TrainArgs(env="humanoid"))
    header, note = capsys.readouterr().out.splitlines()
    assert header.endswith("(999,424 steps), 11 bins, 1 cpu device(s) (total_steps 1,000,000 rounded down to 999,424: whole rollouts of 1 envs x 2048 steps)")
    assert note.startswith("note: humanoid with one environment at a time (the paper's preset) is a long run on a CPU (")
    assert note.endswith("on a GPU, --preset fast trains 2048 environments at once.")
    cli._print_header(SimpleNamespace(config=preset("mountaincar", "paper")), cli.TrainArgs(env="mountaincar"))
    assert "rounded" not in capsys.readouterr().out


def test_phases_and_the_first_chunk_say_how_long_things_take(capsys):
    with phase("compiling"):
        pass
    assert capsys.readouterr().err == "compiling...\ncompiling: 0 s\n"
    config = preset("mountaincar", "paper")
    assert chunked._estimate(config, chunk=1, chunk_seconds=2.0, remaining_updates=20) == (
        f"first chunk: 2,498 steps/s; training should take about 40 s on this {jax.devices()[0].device_kind} device"
    )
    assert [format_duration(seconds) for seconds in (42, 725, 12000)] == ["42 s", "12 min 5 s", "3 h 20 min"]
