"""What every command shows a user around its work: its name, a quiet start, where it writes by default."""

import subprocess
import sys
from pathlib import Path

import pytest

from cnap_jax import cli, evaluate, plot
from cnap_jax.checkpointing import restore_latest
from cnap_jax.pretrain import PretrainConfig
from cnap_jax.runs import abstract_train_state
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
