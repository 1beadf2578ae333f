"""Trains a tiny MountainCar run on 1 and 4 devices and as a seed sweep over 4, or with --cli on 1 device and
through the CLI on 4; prints one JSON line of differences.

Run with XLA_FLAGS=--xla_force_host_platform_device_count=4 (tests/test_parallel.py does):
the device count is fixed when jax starts, so this runs in a process of its own.
"""

import json
import sys
import tempfile

import jax
import numpy as np
import orbax.checkpoint as ocp

from cnap_jax.cli import TrainArgs, config_from_args, main
from cnap_jax.runs.trained import train_keys
from cnap_jax.training.loop import make_train
from cnap_jax.training.parallel import make_mesh, parallel_functions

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


def cli_params(devices: int):
    """The parameters of the same run trained by `python -m cnap_jax.train --devices DEVICES`."""
    run_dir = tempfile.mkdtemp()
    argv = [f"--{name.replace('_', '-')}={value}" for name, value in flags.items()]
    sys.stdout = sys.stderr  # Only the JSON line below goes to stdout.
    assert main(argv + [f"--devices={devices}", f"--out={run_dir}", "--name=run"]) == 0
    sys.stdout = sys.__stdout__
    with ocp.StandardCheckpointer() as checkpointer:
        return checkpointer.restore(f"{run_dir}/run/params")["params"]


one, one_shards, metrics = trained(1, "data")
results = {
    "devices": jax.device_count(),
    "seeds_differ": max_difference(jax.tree.map(lambda x: x[0], one), jax.tree.map(lambda x: x[1], one)),
}
if "--cli" in sys.argv:
    results["cli_4_vs_1"] = max_difference(one, cli_params(4))
else:
    four, four_shards, metrics = trained(4, "data")
    sweep, sweep_shards, _ = trained(4, "seeds")
    results["data_1_vs_4"] = max_difference(one, four)
    # Against the seeds vmapped on one device: tests/test_loop.py checks those equal each seed trained alone.
    results["sweep_vs_one"] = max_difference(sweep, one)
    results["shards"] = [sorted(one_shards), sorted(four_shards), sorted(sweep_shards)]
    results["finite_metrics"] = bool(np.isfinite(np.asarray(metrics["loss/total"])).all())
print(json.dumps(results))
