"""The device-memory bound: a rollout that cannot fit is refused before compiling, in one sentence."""

from cnap_jax import cli
from tiny_runs import TINY_ARGS


def test_a_rollout_larger_than_the_device_is_refused_before_compiling(tmp_path, capsys):
    huge = ["--num-envs", "10000000", "--unroll-length", "1000", "--total-steps", str(10**10), "--minibatches", "1"]
    assert cli.main([*TINY_ARGS, *huge, "--out", str(tmp_path), "--name", "huge"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: a rollout of these settings needs at least 2.4 TB, more than the ") and error.count("\n") == 1
    assert error.endswith("; lower --num-envs or --unroll-length (or --seeds).\n")
    assert not (tmp_path / "huge").exists()
