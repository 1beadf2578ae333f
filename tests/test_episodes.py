"""Episode summaries: one line per sampler of a lanes run, besides the overall one."""

import numpy as np

from cnap_jax.config import AgentConfig, TrainConfig
from cnap_jax.runs.episodes import format_summaries


def test_summaries_split_a_lanes_run_by_sampler():
    lanes = TrainConfig(agent=AgentConfig(kind="cnap", lane_samplers=("manual_gaussian", "uniform")), num_seeds=4)
    returns = np.array([[1.0, 1.0], [1.0, 1.0], [3.0, 3.0], [3.0, 3.0]])
    overall, first, second = format_summaries(lanes, "greedy", returns)
    assert overall.startswith("eval/greedy_return: 2.00 +- 1.00 over 2 episodes x 4 seed(s)")
    assert first.startswith("manual_gaussian: eval/greedy_return: 1.00 +- 0.00 over 2 episodes x 2 seed(s)")
    assert second.startswith("uniform: eval/greedy_return: 3.00 +- 0.00 over 2 episodes x 2 seed(s)")
    assert format_summaries(TrainConfig(num_seeds=4), "greedy", returns) == [overall]
