"""The samplers' names agree: the config's list, the registry of sampler functions and the training command's help."""

import contextlib
import io

import pytest

from cnap_jax import cli
from cnap_jax.agents import samplers
from cnap_jax.config import SAMPLERS


def test_config_and_registry_name_the_same_samplers():
    assert SAMPLERS == tuple(samplers.SAMPLERS)


def test_training_command_help_names_every_sampler():
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), pytest.raises(SystemExit):
        cli.main(["--help"])
    help_text = printed.getvalue()
    assert "--sampler" in help_text
    assert [name for name in SAMPLERS if name not in help_text] == []
