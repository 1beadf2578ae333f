"""`experiments/mujoco_figures.py`: which runs it trains, how its report reads a lanes run, its figures from earlier curves."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from cnap_jax.agents.samplers import SAMPLERS
from cnap_jax.config import AgentConfig, TrainConfig
from tiny_runs import write_run

FOUR_SAMPLERS = ("manual_gaussian", "learned_gaussian", "reuse_policy", "learned_sampling")


def test_mujoco_report_splits_a_lanes_run_into_its_samplers(tmp_path, load_experiment, few_bootstrap_replications):
    script = load_experiment("mujoco_figures")
    runs = tmp_path / "runs"
    summary = lambda mean: {mode: {"mean": mean, "std": 1.0} for mode in ("greedy", "sampled")}  # noqa: E731
    lanes_config = TrainConfig(env="humanoid", agent=AgentConfig(kind="cnap", lane_samplers=FOUR_SAMPLERS), num_seeds=8)
    write_run(runs / "humanoid-lanes", lanes_config, {**summary(0.0), "lanes": {s: summary(100.0 + i) for i, s in enumerate(FOUR_SAMPLERS)}})
    write_run(runs / "humanoid-ppo", dataclasses.replace(lanes_config, agent=AgentConfig(), num_seeds=2), summary(7.0), updates=3)
    # PPO was resumed on another machine; the lanes run has no processes.jsonl (older run folders).
    (runs / "humanoid-ppo" / "processes.jsonl").write_text("".join(
        json.dumps({"resumed_at_update": update, "device": device, **seconds}) + "\n" for update, device, seconds in (
            (0, "cpu", {}),
            (1, "H200", {"seconds": {"compile": 60.4, "initialize": 1.0, "train": 100.0, "evaluate": 20.0}}),
            (2, "cpu", {"seconds": {"compile": 30.0, "initialize": 0.2, "train": 50.0, "evaluate": 9.6}}))))

    args = script.Args(command="report", figures=(5,), envs=("humanoid",), runs_dir=runs, results_dir=tmp_path / "results")
    assert script.selected_runs(args) == [("humanoid", "ppo"), ("humanoid", "lanes")]
    command = script.train_command(dataclasses.replace(args, runs_dir=tmp_path / "fresh"), "humanoid", "lanes")
    assert command[command.index("--seeds") + 1] == "20"
    assert command[command.index("--lane-samplers") + 1:] == list(FOUR_SAMPLERS)
    no_lanes = dataclasses.replace(args, sampler_lanes=False)
    assert script.selected_runs(no_lanes) == [("humanoid", agent) for agent in ("ppo",) + FOUR_SAMPLERS]
    with pytest.raises(SystemExit, match=r"--agents \['manual_gausian'\] are not among the selected envs' agents \(ppo, "):
        script.selected_runs(dataclasses.replace(args, agents=("manual_gausian",)))
    with pytest.raises(SystemExit, match=r"--agents \['expand_all'\]"):  # Only Swimmer's figure expands all.
        script.selected_runs(dataclasses.replace(args, agents=("expand_all",)))

    curves = script.selected_curves(args)
    assert list(curves) == [("humanoid", agent) for agent in ("ppo",) + FOUR_SAMPLERS]
    # learned_gaussian is the second sampler: seeds 2 and 3 of the lanes run.
    np.testing.assert_array_equal(curves["humanoid", "learned_gaussian"].returns, [[21, 22], [31, 32]])
    assert curves["humanoid", "learned_gaussian"].evaluation["greedy"]["mean"] == 101.0
    assert curves["humanoid", "ppo"].lanes == 1 and curves["humanoid", "reuse_policy"].lanes == 4

    script.report(args)
    table = (tmp_path / "results" / "mujoco.md").read_text()
    assert "| humanoid | CNAP Learned-Gaussian | 2 | 4,096 | 27.0 +- 5.0 | 27.0 +- 5.0 at 4,096 | 101.0 +- 1.0 | 101.0 +- 1.0 | nan (4 lanes) | n/a | test card |" in table
    # PPO ran one update longer: at equal steps it is read at the lanes run's last update.
    assert "| humanoid | PPO | 2 | 6,144 | 8.0 +- 5.0 | 7.0 +- 5.0 at 4,096 | 7.0 +- 1.0 | 7.0 +- 1.0 | nan | 90 / 151 / 30 | cpu + H200 |" in table
    # One row of panels, humanoid's: humanoidstandup has no runs here.
    assert matplotlib.image.imread(tmp_path / "results" / "figure5.png").shape[:2] == (385, 1760)

    # A curve of the earlier report that no run folder holds any more is not written over.
    written = tmp_path / "results" / "mujoco_curves.csv"
    with_swimmer = written.read_text() + "swimmer,ppo,0,1,2048,5.0000\n"
    written.write_text(with_swimmer)
    with pytest.raises(SystemExit, match=r"holds curves that no run folder under .* holds \(swimmer/ppo\); writing it would lose them"):
        script.report(args)
    assert written.read_text() == with_swimmer
    script.report(dataclasses.replace(args, replace=True))
    assert "swimmer" not in written.read_text()


def test_mujoco_figure_draws_from_the_curves_csvs_of_earlier_reports(tmp_path, load_experiment):
    script = load_experiment("mujoco_figures")
    header = "env,agent,seed,update,env_steps,episode_return\n"
    rows = lambda agent, returns: "".join(  # noqa: E731
        f"swimmer,{agent},{seed},{update + 1},{2048 * (update + 1)},{value}\n"
        for seed, seed_returns in enumerate(returns) for update, value in enumerate(seed_returns))
    older, newer = tmp_path / "older.csv", tmp_path / "newer.csv"
    older.write_text(header + rows("ppo", [[1, 2], [3, 4]]) + rows("expand_all", [[0, 0], [0, 0]]))
    newer.write_text(header + rows("expand_all", [["nan", 5], [6, 7]]))
    args = script.Args(command="figure", figures=(4,), curves=(older, newer), results_dir=tmp_path / "results")

    curves = script.read_curves(args.curves, script.selected_agents(args))
    assert list(curves) == [("swimmer", "ppo"), ("swimmer", "expand_all")]
    np.testing.assert_array_equal(curves["swimmer", "ppo"][0], [2048, 4096])
    np.testing.assert_array_equal(curves["swimmer", "ppo"][1], [[1, 2], [3, 4]])
    # The newer file's expand-all replaces the older one's.
    np.testing.assert_array_equal(curves["swimmer", "expand_all"][1], [[np.nan, 5], [6, 7]])
    script.main(args)
    # Swimmer's row only: HalfCheetah has no curves in these files.
    assert matplotlib.image.imread(tmp_path / "results" / "figure4.png").shape[:2] == (385, 1760)


class FinishedProcess:
    """Stands for a training process that has already exited with status 0."""

    returncode = 0

    def poll(self):
        return self.returncode


def test_mujoco_train_gives_its_runs_a_shared_compilation_cache(tmp_path, monkeypatch, load_experiment):
    script = load_experiment("mujoco_figures")
    environments = []
    monkeypatch.setattr(script.subprocess, "Popen", lambda command, env, **_: environments.append(env) or FinishedProcess())
    monkeypatch.setattr(script.time, "sleep", lambda seconds: None)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    runs = tmp_path / "runs"
    args = script.Args(command="train", figures=(5,), envs=("humanoid",), runs_dir=runs)

    script.train(args)
    assert [env["JAX_COMPILATION_CACHE_DIR"] for env in environments] == [str(runs / "jax_cache")] * 2  # PPO and the lanes run
    assert (runs / "humanoid-lanes.segments.jsonl").read_text().count('"exit": 0') == 1

    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "own_cache"))
    script.train(args)
    assert environments[-1]["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "own_cache")


def test_the_figures_samplers_and_titles_are_the_registry_s(load_experiment):
    script = load_experiment("mujoco_figures")
    assert set(script.SAMPLERS) <= set(script.SAMPLER_TITLES) <= set(SAMPLERS)
    assert set(script.agents_of("swimmer")) - {"ppo"} <= set(script.SAMPLER_TITLES)


def test_a_report_without_runs_writes_nothing_over_earlier_results(tmp_path, load_experiment):
    script = load_experiment("mujoco_figures")
    results = tmp_path / "results"
    results.mkdir()
    (results / "mujoco_curves.csv").write_text("earlier curves\n")
    args = script.Args(command="report", runs_dir=tmp_path / "no_runs", results_dir=results)
    with pytest.raises(SystemExit, match="nothing was written"):
        script.report(args)
    assert (results / "mujoco_curves.csv").read_text() == "earlier curves\n"
    assert not (results / "mujoco.md").exists()


def test_a_failed_training_process_is_named_with_its_last_error_line(tmp_path, load_experiment, capsys):
    script = load_experiment("mujoco_figures")
    fails = [sys.executable, "-c", "import sys; print('error: the disk is full.'); print('  step 8: what came before'); sys.exit(1)"]
    stops = [sys.executable, "-c", "import sys; sys.exit(124)"]
    assert script.run_commands([("fails", fails), ("stops", stops)], tmp_path, jobs=2) == ["fails"]
    assert f"  fails failed: error: the disk is full. ({tmp_path / 'fails.log'})" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="fails failed"):
        script.exit_if_failed(["fails"])


def test_figure_names_a_missing_curves_file_in_one_sentence(tmp_path, load_experiment):
    script = load_experiment("mujoco_figures")
    args = script.Args(command="figure", curves=(tmp_path / "gone.csv",), results_dir=tmp_path / "results")
    with pytest.raises(SystemExit, match=f"--curves {tmp_path / 'gone.csv'}: no such file"):
        script.figures_from_curves(args)


def test_a_signal_stops_the_training_processes_once_records_them_and_ends_the_script(tmp_path, load_experiment, capsys):
    script = load_experiment("mujoco_figures")
    # Stops 2 s after its SIGTERM, as a run that finishes its chunk first; it must be asked once.
    slow_to_stop = [sys.executable, "-c", "import signal, sys, time; signal.signal(signal.SIGTERM, lambda *_: (time.sleep(2), "
                    "sys.exit(143))); print('training', flush=True); time.sleep(60)"]
    threading.Timer(3, os.kill, (os.getpid(), signal.SIGTERM)).start()
    with pytest.raises(SystemExit) as stopped:
        script.run_commands([("first", slow_to_stop), ("second", slow_to_stop)], tmp_path, jobs=1)
    assert stopped.value.code == 128 + signal.SIGTERM
    out, err = capsys.readouterr()
    assert out.count("stopping first at SIGTERM; repeat the command to resume it") == 1
    assert "start second" not in out
    assert json.loads((tmp_path / "first.segments.jsonl").read_text())["exit"] == 128 + signal.SIGTERM
    assert err == "stopped by SIGTERM; the runs keep their checkpoints: repeat the command to resume them.\n"


def test_improvement_without_a_cnap_and_ppo_pair_writes_nothing(tmp_path, load_experiment):
    script = load_experiment("mujoco_figures")
    curves = tmp_path / "mujoco_curves.csv"
    curves.write_text("env,agent,seed,update,env_steps,episode_return\nhumanoid,ppo,0,1,2048,5.0\n")
    args = script.Args(command="improvement", curves=(curves,), results_dir=tmp_path / "results")
    with pytest.raises(SystemExit, match="hold no CNAP curve beside PPO's of the selected envs; nothing was written"):
        script.improvement(args)
    assert not (tmp_path / "results" / "mujoco_improvement.md").exists()


@pytest.mark.parametrize("script_name", ["mujoco_figures", "parallel_regime"])
def test_sizes_below_one_and_unwritable_folders_are_refused_before_any_work(tmp_path, load_experiment, script_name):
    script = load_experiment(script_name)
    with pytest.raises(SystemExit, match="^error: --num-envs must be positive; got 0.$"):
        script.main(script.Args(command="train", num_envs=0, runs_dir=tmp_path / "runs"))
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(SystemExit, match=f"^error: --runs-dir {blocker / 'runs'}: {blocker} is a file, not a folder"):
        script.main(script.Args(command="train", runs_dir=blocker / "runs"))
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("command", [
    ["mountaincar.py", "measure", "--seeds", "0"], ["mujoco_figures.py", "train", "--agents", "bogus"],
    ["parallel_regime.py", "train", "--num-envs", "0"],
], ids=["mountaincar", "mujoco_figures", "parallel_regime"])
def test_a_script_s_refusal_is_its_line_and_exit_code_2(command):
    script = Path(__file__).parents[1] / "experiments" / command[0]
    completed = subprocess.run([sys.executable, str(script), *command[1:]], capture_output=True, text=True, timeout=300)
    assert completed.returncode == 2, completed.stderr[-2000:]
    assert completed.stderr.startswith("error: ") and completed.stderr.count("\n") == 1, completed.stderr


def test_a_damaged_run_file_or_curves_file_is_one_sentence_naming_it(tmp_path, load_experiment):
    script = load_experiment("mujoco_figures")
    runs = tmp_path / "runs"
    write_run(runs / "humanoid-ppo", TrainConfig(env="humanoid", num_seeds=2), {"greedy": {"mean": 1.0, "std": 1.0}})
    (runs / "humanoid-ppo" / "eval.json").write_text('{"greedy": ')
    args = script.Args(command="report", envs=("humanoid",), agents=("ppo",), runs_dir=runs, results_dir=tmp_path / "results")
    with pytest.raises(SystemExit, match=r"^error: .*eval.json does not read as a run folder's eval.json \(JSONDecodeError: .*\). Mend or move"):
        script.report(args)
    metrics = runs / "humanoid-ppo" / "metrics.csv"
    with pytest.raises(SystemExit, match=f"^error: --curves {metrics} is not a report's mujoco_curves.csv: it lacks the columns agent, env, "):
        script.figures_from_curves(dataclasses.replace(args, command="figure", curves=(metrics,)))


def test_a_run_folder_whose_run_is_another_env_or_agent_than_its_name_is_refused(tmp_path, load_experiment):
    script = load_experiment("mujoco_figures")
    runs = tmp_path / "runs"
    write_run(runs / "swimmer-ppo", TrainConfig(env="mountaincar", num_seeds=2), {"greedy": {"mean": 1.0, "std": 1.0}})
    args = script.Args(command="report", envs=("swimmer",), agents=("ppo",), runs_dir=runs, results_dir=tmp_path / "results")
    with pytest.raises(SystemExit, match=r"^error: .*swimmer-ppo holds a run of mountaincar, ppo, not of swimmer, ppo as its name says"):
        script.report(args)
    assert not (tmp_path / "results").exists()
