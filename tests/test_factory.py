"""`make_agent`: what it refuses before building anything."""

import pytest

from cnap_jax.config import ConfigError
from cnap_jax.training.loop import make_train
from tiny_runs import cnap_config


def test_expand_all_over_the_limit_is_refused():
    with pytest.raises(ConfigError, match="expand_all_limit"):
        make_train(cnap_config("expand_all", num_bins=11, expand_all_limit=10))
