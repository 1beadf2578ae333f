"""`experiments/mountaincar.py`: its rows keep the keys of the committed stores and build their ablations."""

import numpy as np


def test_mountaincar_rows_keep_their_keys_and_build_their_ablations(load_experiment):
    script = load_experiment("mountaincar")
    assert script.Variant("cnap_r", 10).key == "cnap_r/10/1"  # As in the 10-seed store.
    zeroed = script.Variant("cnap_r", 10, planning="zeroed")
    assert zeroed.key == "cnap_r/10/1/planning=zeroed" and zeroed.changes == "planning zeroed"
    keys = [variant.key for _, variants in script.TABLES.values() for variant in variants]
    assert len(set(keys)) == len({variant for _, variants in script.TABLES.values() for variant in variants})
    baseline = script.Variant("ppo_transe", 10).config(seeds=2, eval_episodes=3, seed=0)
    assert (baseline.agent.kind, baseline.agent.planning, baseline.agent.pretrain_episodes) == ("cnap", "none", 1000)
    authors_b = script.TABLES["authors"][1][1].config(seeds=2, eval_episodes=3, seed=0)
    assert (authors_b.agent.executor, authors_b.agent.policy_head_init, authors_b.ppo.gae_lambda) == ("cartpole_tree", "pytorch", 1.0)
    assert script.Variant("cnap_b", 10, preset="authors").ppo_reference == script.Variant("ppo", 10, preset="authors")
    row = script.Row(0.0, 0.0, [0.0, 1.0], [0.0, 0.0], [0, 0], 1.0, "cpu", training_rollout_means=[[-3.0, 2.0, float("nan")], [1.0, -1.0, 0.5]])
    np.testing.assert_array_equal(script.authors_reading(row), [2.0, 1.0])
