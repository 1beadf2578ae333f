"""Sharded training on 4 virtual CPU devices equals training on one device."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import json
    import sys
    import tempfile
    import jax
    import numpy as np
    import orbax.checkpoint as ocp
    from cnap_jax.cli import TrainArgs, config_from_args, main
    from cnap_jax.training.parallel import make_mesh, parallel_functions
    from cnap_jax.runs.run_folder import train_keys
    from cnap_jax.training.loop import make_train

    flags = dict(env="mountaincar", seeds=4, total_steps=3 * 8 * 8, num_envs=8, unroll_length=8, epochs=2,
                 minibatches=4, episode_length=6, bins=5, eval_episodes=2)
    config = config_from_args(TrainArgs(**flags))
    trainer = make_train(config)
    keys = train_keys(config)

    def trained(devices, mode):
        init, run = parallel_functions(trainer, keys, make_mesh(devices), mode, config.ppo.num_updates)
        states, metrics = run(init(keys))
        shards = {len(leaf.sharding.device_set) for leaf in jax.tree.leaves(states.env_state)}
        return jax.device_get(states.params), shards, metrics

    def max_difference(a, b):
        return max(float(np.abs(x - y).max()) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    one, one_shards, _ = trained(1, "data")
    four, four_shards, metrics = trained(4, "data")
    sweep, sweep_shards, _ = trained(4, "seeds")
    alone = [jax.device_get(jax.jit(trainer.train)(key)[0].params) for key in keys]
    sweep_vs_alone = max(
        max_difference(jax.tree.map(lambda x: x[i], sweep), alone[i]) for i in range(4)
    )
    run_dir = tempfile.mkdtemp()
    argv = [f"--{name.replace('_', '-')}={value}" for name, value in flags.items()]
    sys.stdout = sys.stderr  # Only the JSON line below goes to stdout.
    assert main(argv + ["--devices=4", f"--out={run_dir}", "--name=run"]) == 0
    sys.stdout = sys.__stdout__
    with ocp.StandardCheckpointer() as checkpointer:
        cli_params = checkpointer.restore(f"{run_dir}/run/params")["params"]
    seeds_differ = max_difference(jax.tree.map(lambda x: x[0], one), jax.tree.map(lambda x: x[1], one))
    print(json.dumps({
        "devices": jax.device_count(),
        "data_1_vs_4": max_difference(one, four),
        "sweep_vs_alone": sweep_vs_alone,
        "cli_4_vs_1": max_difference(one, cli_params),
        "seeds_differ": seeds_differ,
        "shards": [sorted(one_shards), sorted(four_shards), sorted(sweep_shards)],
        "finite_metrics": bool(np.isfinite(np.asarray(metrics["loss/total"])).all()),
    }))
    """
)


@pytest.fixture(scope="module")
def results():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    completed = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600, check=True
    )
    return json.loads(completed.stdout.strip().splitlines()[-1])


def test_four_virtual_devices(results):
    assert results["devices"] == 4
    assert results["shards"] == [[1], [4], [4]]
    assert results["finite_metrics"]


def test_data_parallel_equals_one_device(results):
    assert results["data_1_vs_4"] < 1e-5
    assert results["seeds_differ"] > 1e-3  # The comparison is not between identical seeds.


def test_cli_on_four_devices_equals_one_device(results):
    assert results["cli_4_vs_1"] < 1e-5


def test_seed_sweep_equals_separate_runs(results):
    assert results["sweep_vs_alone"] < 1e-5
