"""`experiments/parallel_regime.py`: the units it trains, its wall-clock timeline and its report's tables."""

import csv
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
import tensorboardX

from cnap_jax.agents.samplers import SAMPLERS
from cnap_jax.config import preset
from cnap_jax.training.checkpoints import config_to_json

EXPERIMENTS = Path(__file__).parents[1] / "experiments"
BATCH = 2048
UPDATES = 40
CHECKPOINT_EVERY = 4
"""With 40 updates, chunks of 2 updates (`cnap_jax.training.chunked.chunk_size`)."""

def log_process(run_dir: Path, updates: range, compile_seconds: float, suffix: str) -> None:
    """The events of one training process: its first chunk ends `compile_seconds` + 2 s after it starts, then 1 s per update."""
    writer = tensorboardX.SummaryWriter(str(run_dir / "tensorboard" / "seed_0"), filename_suffix=suffix)
    start = time.time()  # The writer's first event (its file version) was written just now.
    for update in updates:
        chunk_end = updates[0] + (update - updates[0]) // 2 * 2 + 1  # A chunk's updates are logged when it ends.
        writer.add_scalar("train/env_steps", update * BATCH, update * BATCH, walltime=start + compile_seconds + chunk_end - updates[0] + 1)
    writer.close()


def fabricate_run(runs_dir: Path, env: str, agent: str, offset: float, seeds: int = 3, card: str = "test card") -> Path:
    """A finished run of ours: two processes (the second resumed at update 20 after logging to 24), training return offset + update + seed."""
    run_dir = runs_dir / f"{env}-{agent}"
    run_dir.mkdir(parents=True)
    fast = preset(env, "fast")
    config = dataclasses.replace(fast, num_seeds=seeds, ppo=dataclasses.replace(fast.ppo, num_envs=16, unroll_length=128, total_steps=UPDATES * BATCH))
    (run_dir / "config.json").write_text(json.dumps(config_to_json(config)))
    with (run_dir / "metrics.csv").open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["seed", "update", "train/env_steps", "train/episode_return"])
        writer.writerows([seed, update, update * BATCH, offset + update + seed] for update in range(1, UPDATES + 1) for seed in range(seeds))
    log_process(run_dir, range(1, 25), 8.0, ".0")
    log_process(run_dir, range(21, UPDATES + 1), 3.0, ".1")
    for seed in range(seeds):
        with tensorboardX.SummaryWriter(str(run_dir / "tensorboard" / f"seed_{seed}"), filename_suffix=".2") as writer:
            writer.add_scalar("eval/sampled_return", offset + seed, UPDATES * BATCH)
    (run_dir / "processes.jsonl").write_text("".join(json.dumps({"device": card, "jax": "0.0"}) + "\n" for _ in range(2)))
    (run_dir / "eval.json").write_text(json.dumps({"sampled": {"mean": offset, "std": 1.0}, "device": card}))
    (runs_dir / f"{env}-{agent}.segments.jsonl").write_text('{"seconds": 30.0, "exit": -15}\n{"seconds": 25.0, "exit": 0}\n')
    (runs_dir / f"{env}-{agent}.provenance.jsonl").write_text(json.dumps(
        {"command": ["python", "-m", "cnap_jax.train", "--checkpoint-every", str(CHECKPOINT_EVERY)], "code": "abc1234"}) + "\n")
    return run_dir


def fabricate_brax(runs_dir: Path, env: str, seed: int) -> None:
    """A Brax seed: evaluations every 10 updates, returning 50 + seed + updates / 10, its first epoch 6 s of compilation above the steady 10 s."""
    evals = [{"step": step * BATCH, "return": 50.0 + seed + step / 10, "return_std": 1.0, "training_seconds": step + 6.0 * (step > 0),
              "process_seconds": 0.0} for step in range(0, UPDATES + 1, 10)]
    (runs_dir / f"{env}-brax").mkdir(parents=True, exist_ok=True)
    (runs_dir / f"{env}-brax" / f"seed_{seed}.json").write_text(json.dumps(
        {"evals": evals, "seconds": 60.0, "device": "test card", "jax": "0.0", "code": "abc1234", "command": "brax"}))


def report_sections(text: str) -> dict[str, str]:
    """A report's sections by their heading (the text after `## `)."""
    return {section.split("\n")[0]: section for section in text.split("\n## ")}


def row(section: str, start: str) -> str:
    """The table row of a report section that starts with `start`."""
    return next(line for line in section.splitlines() if line.startswith(start))


def test_units_are_queued_in_order_and_resume_only_with_a_checkpoint(tmp_path, load_experiment):
    script = load_experiment("parallel_regime")
    args = script.Args(command="train", envs=("humanoid", "ant"), runs_dir=tmp_path)
    names = [script.unit_name(*unit) for unit in script.units(args)]
    assert names[:6] == ["humanoid-ppo", "humanoid-manual_gaussian", "humanoid-brax-seed0", "humanoid-brax-seed1",
                         "humanoid-brax-seed2", "humanoid-learned_gaussian"]
    assert names[6] == "ant-ppo" and len(names) == 12

    command = script.unit_command(args, "humanoid", "manual_gaussian", None)
    assert command[command.index("--total-steps") + 1] == str(64 * 327_680)  # 20,971,520 env steps on humanoid.
    assert command[command.index("--seeds") + 1] == "3" and command[-4:] == ["--agent", "cnap", "--sampler", "manual_gaussian"]
    assert "--preset" in command and command[command.index("--preset") + 1] == "fast"
    (tmp_path / "humanoid-ppo" / "checkpoints" / "16").mkdir(parents=True)
    assert script.unit_command(args, "humanoid", "ppo", None)[-2:] == ["--resume", str(tmp_path / "humanoid-ppo")]
    brax = script.unit_command(args, "ant", "brax", 1)
    assert brax[brax.index("--brax-seed") + 1] == "1"
    fabricate_brax(tmp_path, "ant", 1)
    assert script.unit_command(args, "ant", "brax", 1) is None


def test_a_unit_that_cannot_resume_starts_only_if_its_estimate_fits(tmp_path, load_experiment):
    script = load_experiment("parallel_regime")
    args = script.Args(command="train", envs=("humanoid",), runs_dir=tmp_path)
    # 3 x 20,971,520 env steps at 293k per second, plus the allowance; a Brax seed at 189k per second plus its own.
    assert script.seconds_needed(args, "humanoid", "manual_gaussian", None) == pytest.approx(214.7 + 90, abs=0.1)
    assert script.seconds_needed(args, "humanoid", "brax", 0) == pytest.approx(111.0 + 150, abs=0.1)
    (tmp_path / "humanoid-manual_gaussian" / "checkpoints" / "16").mkdir(parents=True)
    assert script.seconds_needed(args, "humanoid", "manual_gaussian", None) == 0.0
    fabricate_brax(tmp_path, "humanoid", 0)
    assert script.seconds_needed(args, "humanoid", "brax", 1) == 60.0  # The finished seed's seconds.

    figures = load_experiment("mujoco_figures")
    command = [sys.executable, "-c", "pass"]
    needed = {"fits": 1.0, "waits": 99.5, "never_fits": 500.0}
    figures.run_commands([(name, command) for name in needed], tmp_path / "runs", time_limit=100.0, seconds_needed=needed.get)
    # After "fits" (and a second's poll) less than 99 s are left; a unit that fits no call at all starts when its turn comes.
    assert sorted(path.name for path in (tmp_path / "runs").glob("*.segments.jsonl")) == [
        "fits.segments.jsonl", "never_fits.segments.jsonl"]


def test_train_does_not_import_rliable(tmp_path):
    """The GPU machine has no rliable: only `report` may import cnap_jax.stats."""
    script = Path(__file__).parent / "scripts" / "train_without_rliable.py"
    subprocess.run([sys.executable, str(script), str(tmp_path)], check=True, cwd=EXPERIMENTS.parent)


def test_timeline_takes_compilation_out_of_each_process(tmp_path, load_experiment):
    script = load_experiment("parallel_regime")
    run_dir = fabricate_run(tmp_path, "humanoid", "ppo", 0.0)
    seconds, compile_seconds = script.training_timeline(run_dir, UPDATES, BATCH, CHECKPOINT_EVERY)
    # One second per update at the end of each chunk of 2, the second process's updates 21-24 counted once.
    np.testing.assert_allclose([seconds[update] for update in range(1, UPDATES + 1)],
                               [update + update % 2 for update in range(1, UPDATES + 1)], atol=0.05)
    np.testing.assert_allclose(compile_seconds, [8.0, 3.0], atol=0.05)


def test_report_compares_at_equal_steps_and_equal_wall_clock(tmp_path, load_experiment, few_bootstrap_replications):
    script = load_experiment("parallel_regime")
    runs = tmp_path / "runs"
    fabricate_run(runs, "humanoid", "ppo", 0.0)
    fabricate_run(runs, "humanoid", "manual_gaussian", 100.0)
    for seed in range(3):
        fabricate_brax(runs, "humanoid", seed)
    args = script.Args(command="report", envs=("humanoid",), runs_dir=runs, results_dir=tmp_path / "results")
    script.report(args)
    text = (tmp_path / "results" / "parallel_regime.md").read_text()
    # 40 updates in 40 s over 3 seeds: 13.3 s per seed; compilation apart; the wall of both processes.
    assert "| humanoid | PPO (ours) | 3 | 81,920 | 8, 3 | 13.3 | 6,144 | 55 | 1.0 +- 0.8 | test card | 0.0 | abc1234 |" in text
    assert "| humanoid | Brax PPO | 3 | 81,920 | 6, 6, 6 | 40.0 | 2,048 | 180 | 55.0 +- 0.8 | test card | 0.0 | abc1234 |" in text
    sections = report_sections(text)
    # At equal steps our scores are the mean of the last 10% of the 40 updates (37-40), Brax's its last evaluation.
    at_steps = sections["humanoid, at 81,920 env steps"]
    assert "| PPO (ours) | training return | 39.5 [" in at_steps and "| Brax PPO | evaluation return | 55.0 [" in at_steps
    assert row(at_steps, "| CNAP Manual-Gaussian | training return | 139.5 [").endswith("| 1.00 [1.00, 1.00] |")
    # At equal wall-clock (13.3 s per seed, where our runs end) Brax has made 10 updates, after 10 s.
    assert "| Brax PPO | evaluation return | 52.0 [" in sections["humanoid, at 13.3 training seconds per seed"]
    assert "humanoid, CNAP Manual-Gaussian against our PPO at 81,920 env steps: ahead (P = 1.00 [1.00, 1.00])." in text
    final = sections["humanoid, final evaluation (sampled policy, 128 episodes per seed)"]
    assert row(final, "| CNAP Manual-Gaussian | 101.0 [").endswith("| 1.00 [1.00, 1.00] | 1.00 [1.00, 1.00] |")
    assert row(final, "| PPO (ours) | 1.0 [").endswith("| — | 0.00 [0.00, 0.00] |")
    assert "Not finished or not run: humanoid-learned_gaussian." in text
    assert "different cards" not in text
    assert matplotlib.image.imread(tmp_path / "results" / "parallel_regime.png").shape[:2] == (396, 1210)


def test_report_says_when_the_seconds_come_from_different_cards(tmp_path, load_experiment, few_bootstrap_replications):
    script = load_experiment("parallel_regime")
    runs = tmp_path / "runs"
    fabricate_run(runs, "humanoid", "ppo", 0.0, card="card A")
    fabricate_run(runs, "humanoid", "manual_gaussian", 100.0, card="card B")
    script.report(script.Args(command="report", envs=("humanoid",), runs_dir=runs, results_dir=tmp_path / "results"))
    sections = report_sections((tmp_path / "results" / "parallel_regime.md").read_text())
    sentence = "The runs trained on different cards (card A; card B): their seconds do not compare."
    assert sentence in sections["humanoid, at 13.3 training seconds per seed"]
    assert sentence not in sections["humanoid, at 81,920 env steps"]


def test_a_damaged_brax_result_is_one_sentence_naming_it(tmp_path, load_experiment):
    script = load_experiment("parallel_regime")
    fabricate_brax(tmp_path, "humanoid", 0)
    result = tmp_path / "humanoid-brax" / "seed_0.json"
    result.write_text(result.read_text()[:20])
    args = script.Args(command="train", envs=("humanoid",), runs_dir=tmp_path)
    with pytest.raises(SystemExit, match=f"^error: {result} does not read as a run folder's seed_0.json \\(JSONDecodeError: .*Mend or move aside {result}"):
        script.seconds_needed(args, "humanoid", "brax", 1)


def test_a_report_without_runs_writes_nothing_over_the_earlier_report(tmp_path, load_experiment):
    script = load_experiment("parallel_regime")
    report = tmp_path / "results" / "parallel_regime.md"
    report.parent.mkdir()
    report.write_text("earlier report\n")
    with pytest.raises(SystemExit, match="nothing was written"):
        script.report(script.Args(command="report", envs=("humanoid",), runs_dir=tmp_path / "no_runs", results_dir=report.parent))
    assert report.read_text() == "earlier report\n"


@pytest.mark.slow
def test_tiny_train_of_ours_and_brax_then_report(tmp_path):
    """Minutes on a CPU: PPO and Brax on humanoid, 2 seeds x 2 updates of 4 envs, through the command line."""
    common = ["--envs", "humanoid", "--seeds", "2", "--total-steps", "1280", "--num-envs", "4", "--eval-episodes", "2",
              "--runs-dir", str(tmp_path / "runs")]
    script = EXPERIMENTS / "parallel_regime.py"
    subprocess.run([sys.executable, str(script), "train", "--agents", "ppo", "brax", *common], check=True)
    subprocess.run([sys.executable, str(script), "report", "--agents", "ppo", "brax", *common, "--results-dir", str(tmp_path / "results")], check=True)
    text = (tmp_path / "results" / "parallel_regime.md").read_text()
    assert "| humanoid | PPO (ours) | 2 | 1,280 |" in text and "| humanoid | Brax PPO | 2 | 1,280 |" in text


def test_its_cnap_agents_are_samplers_of_the_registry(load_experiment):
    script = load_experiment("parallel_regime")
    assert set(script.CNAP_AGENTS) <= set(SAMPLERS)
    assert set(script.AGENTS) == set(script.CNAP_AGENTS) | {"ppo", "brax"} == set(script.TITLES) == set(script.COLORS)
