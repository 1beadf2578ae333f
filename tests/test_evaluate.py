"""`python -m cnap_jax.evaluate`: it reproduces the run's evaluation, draws frames and videos, falls back and warns in one line."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import matplotlib.image
import numpy as np
import pytest

from cnap_jax import cli, evaluate
from cnap_jax.gnn_executor.storage import default_executor_root
from cnap_jax.runs import training_run
from tiny_runs import TINY_ARGS, problem_lines


def test_evaluate_cli_reproduces_the_run_s_evaluation_and_draws_frames(reference_run, tmp_path, capsys):
    run_dir = reference_run.run_dir
    strip = tmp_path / "frames.png"
    capsys.readouterr()
    assert evaluate.main([str(run_dir), "--episodes", "5", "--frames", str(strip)]) == 0
    printed = capsys.readouterr().out
    # Same evaluation keys and episode count as the training run's final evaluation.
    greedy = json.loads((run_dir / "eval.json").read_text())["greedy"]
    assert f"eval/greedy_return: {greedy['mean']:.2f} +- {greedy['std']:.2f} over 5 episodes x 2 seed(s)" in printed
    image = matplotlib.image.imread(strip)
    assert image.shape[:2] == (240, 8 * 320 + 7 * 4)
    frames = [image[:, i * 324 : i * 324 + 320, :3] for i in range(8)]
    assert not np.array_equal(frames[0], frames[-1]), "the car should move during the episode"


def test_evaluate_cli_writes_a_video(reference_run, tmp_path, capsys):
    imageio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    video = tmp_path / "episode.mp4"
    capsys.readouterr()
    assert evaluate.main([str(reference_run.run_dir), "--episodes", "1", "--video", str(video)]) == 0
    printed = capsys.readouterr().out
    num_frames = int(printed.split("recorded one greedy episode of seed 0: ")[1].split(" frames")[0])
    reader = imageio.get_reader(video)
    assert reader.count_frames() == num_frames
    assert reader.get_meta_data()["size"] == (320, 240)


def test_evaluate_cli_on_a_folder_without_checkpoints(tmp_path, capsys):
    assert evaluate.main([str(tmp_path)]) == 2
    assert "holds no checkpoints/ folder: it is not a run folder of cnap_jax.train" in capsys.readouterr().err
    assert evaluate.main([str(tmp_path / "typo")]) == 2
    assert capsys.readouterr().err == f"error: {tmp_path / 'typo'}: there is no such folder.\n"


@pytest.mark.slow
def test_evaluate_cli_renders_a_mujoco_run(tmp_path):
    args = [*TINY_ARGS[TINY_ARGS.index("--seeds"):], "--env", "swimmer", "--out", str(tmp_path), "--name", "swimmer"]
    trained = subprocess.run([sys.executable, "-m", "cnap_jax.train", *args], capture_output=True, text=True, timeout=900)
    assert trained.returncode == 0, trained.stderr
    strip = tmp_path / "swimmer.png"
    result = subprocess.run(
        [sys.executable, "-m", "cnap_jax.evaluate", str(tmp_path / "swimmer"), "--episodes", "2", "--frames", str(strip)],
        capture_output=True, text=True, timeout=600,
    )
    if result.returncode == 3 and "MuJoCo cannot render here" in result.stderr:
        pytest.skip(result.stderr.strip())
    assert result.returncode == 0, result.stderr
    assert "eval/greedy_return:" in result.stdout
    assert matplotlib.image.imread(strip).shape[:2] == (240, 8 * 320 + 7 * 4)


def test_evaluate_falls_back_to_the_final_params_without_checkpoints(tmp_path, reference_run, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    shutil.rmtree(run_dir / "checkpoints")
    capsys.readouterr()
    assert evaluate.main([str(run_dir), "--episodes", "5"]) == 0
    greedy = json.loads((run_dir / "eval.json").read_text())["greedy"]
    assert f"eval/greedy_return: {greedy['mean']:.2f} +- {greedy['std']:.2f} over 5 episodes x 2 seed(s)" in capsys.readouterr().out


@pytest.mark.parametrize("damage", ["truncated config", "a field of the wrong type", "corrupt params"])
def test_evaluate_refuses_damaged_final_files_in_one_sentence(tmp_path, reference_run, capsys, damage):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    shutil.rmtree(run_dir / "checkpoints")
    config_path = run_dir / "config.json"
    if damage == "truncated config":
        config_path.write_text("{")
    elif damage == "a field of the wrong type":
        config_path.write_text(config_path.read_text().replace('"num_seeds": 2', '"num_seeds": "2"'))
    else:
        for file in (run_dir / "params").rglob("*"):
            if file.is_file() and file.parent.name == "d":
                file.write_text("garbage")
    damaged = "config.json" if "config" in damage or "field" in damage else "params"
    capsys.readouterr()
    assert evaluate.main([str(run_dir), "--episodes", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {run_dir / damaged} does not read as a run folder's {damaged} (") and err.count("\n") == 1, err


@pytest.mark.parametrize("finished", [False, True], ids=["unfinished", "finished"])
def test_evaluate_warns_about_a_corrupt_checkpoint_in_one_line(tmp_path, reference_run, capfd, finished):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    if not finished:
        (run_dir / "eval.json").unlink()
    newest = max(int(path.name) for path in (run_dir / "checkpoints").iterdir())
    (run_dir / "checkpoints" / str(newest) / "meta" / "metadata").write_text('{"update": ')
    capfd.readouterr()
    assert evaluate.main([str(run_dir), "--episodes", "5"]) == 0
    captured = capfd.readouterr()
    # A finished run's params/ are its last update's: the evaluation is the run's own, not an older checkpoint's.
    using = "its final params/" if finished else str(newest - 2)
    assert problem_lines(captured.err) == [f"warning: {run_dir}: checkpoint {newest} is unusable (JSONDecodeError: Expecting value: line 1 column 12 (char 11)); using {using}."]
    assert f"checkpoint {newest if finished else newest - 2} of " in captured.out
    if finished:
        greedy = json.loads((run_dir / "eval.json").read_text())["greedy"]
        assert f"eval/greedy_return: {greedy['mean']:.2f} +- {greedy['std']:.2f} over 5 episodes" in captured.out


def test_evaluate_says_in_one_sentence_that_its_frames_cannot_be_written(reference_run, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    strip = tmp_path / "file" / "frames.png"
    assert evaluate.main([str(reference_run.run_dir), "--episodes", "1", "--frames", str(strip)]) == 2
    captured = capsys.readouterr()
    assert problem_lines(captured.err) == [f"error: --frames {strip}: {tmp_path / 'file'} is a file, not a folder; choose another --frames."]
    assert captured.out == "", "refused before the evaluation"


def test_evaluate_refuses_a_folder_as_its_frames_before_evaluating(tmp_path, reference_run, capsys):
    assert evaluate.main([str(reference_run.run_dir), "--frames", str(tmp_path)]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"error: --frames {tmp_path} is a folder; name the file to write, e.g. --frames {tmp_path / 'frames.png'}.\n"
    assert captured.out == "", "nothing was evaluated"


@pytest.mark.parametrize("flag, name", [("--frames", "frames.xyz"), ("--frames", "frames"), ("--video", "episode.gif")])
def test_evaluate_refuses_a_format_it_cannot_write_before_evaluating(tmp_path, reference_run, capsys, flag, name):
    assert evaluate.main([str(reference_run.run_dir), flag, str(tmp_path / name)]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(f"error: {flag} {tmp_path / name} has ") and "names no format it writes" in captured.err
    assert captured.out == "", "nothing was evaluated"


def test_evaluate_uses_a_finished_runs_params_when_no_checkpoint_is_usable(tmp_path, reference_run, capfd):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    for step in (run_dir / "checkpoints").iterdir():
        (step / "meta" / "metadata").write_text('{"update": ')
    capfd.readouterr()
    assert evaluate.main([str(run_dir), "--episodes", "5"]) == 0
    captured = capfd.readouterr()
    lines = problem_lines(captured.err)
    assert len(lines) == 1 and lines[0].startswith(f"warning: {run_dir}: no checkpoint is usable (step ") and lines[0].endswith("); using its final params/.")
    assert "move" not in lines[0], "no advice to train it again: nothing is lost"
    greedy = json.loads((run_dir / "eval.json").read_text())["greedy"]
    assert f"eval/greedy_return: {greedy['mean']:.2f} +- {greedy['std']:.2f} over 5 episodes x 2 seed(s)" in captured.out


def test_a_cnap_run_whose_executor_folder_changed_is_refused_in_one_sentence_in_the_same_process(tmp_path, capsys):
    executor = tmp_path / "executor"
    shutil.copytree(default_executor_root() / "binary", executor)
    run_dir = tmp_path / "runs" / "cnap"
    arguments = [*TINY_ARGS, "--agent", "cnap", "--executor", str(executor), "--pretrain-episodes", "0", "--eval-episodes", "1"]
    assert cli.main([*arguments, "--out", str(tmp_path / "runs"), "--name", "cnap"]) == 0
    assert len(json.loads((run_dir / "processes.jsonl").read_text().splitlines()[0])["executor_sha256"]) == 64
    shutil.rmtree(executor)
    shutil.copytree(default_executor_root() / "erdos_renyi", executor)  # Pretrained anew into the same folder, as --replace does.
    capsys.readouterr()
    assert evaluate.main([str(run_dir), "--episodes", "1"]) == 2
    assert f"error: {run_dir} was trained with another executor than its config's ({executor}) holds now" in capsys.readouterr().err
    shutil.rmtree(executor)
    assert evaluate.main([str(run_dir), "--episodes", "1"]) == 2
    assert capsys.readouterr().err.startswith("error: agent.executor must be one of ")


@pytest.mark.parametrize("flag", ["--episodes", "--width", "--height", "--fps"])
def test_evaluate_refuses_sizes_below_one_before_evaluating(tmp_path, flag, capsys):
    assert evaluate.main([str(tmp_path), flag, "0"]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"error: {flag[2:]} must be positive; got 0.\n" and captured.out == ""


def test_sigterm_during_the_evaluation_is_one_sentence(reference_run, monkeypatch, capsys):
    def terminated(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # The handler raises before this ends.

    monkeypatch.setattr(evaluate, "evaluate_seeds", terminated)
    previous_handler = signal.getsignal(signal.SIGTERM)
    capsys.readouterr()
    assert evaluate.main([str(reference_run.run_dir), "--episodes", "2"]) == 143
    assert capsys.readouterr().err.endswith(
        "stopped by SIGTERM; the evaluation writes nothing but what it prints, and the run folder is as it was.\n"
    )
    assert signal.getsignal(signal.SIGTERM) is previous_handler


def test_sigterm_during_the_training_command_s_evaluation_names_the_resume_command(tmp_path, monkeypatch, capsys):
    def terminated(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)

    monkeypatch.setattr(training_run, "evaluate_seeds", terminated)
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run"]) == 143
    assert capsys.readouterr().err.endswith(
        f"stopped by SIGTERM; continue from the newest checkpoint with: python -m cnap_jax.train --resume {tmp_path / 'run'}\n"
    )
    assert not (tmp_path / "run" / "eval.json").exists()
    monkeypatch.undo()
    assert cli.main(["--resume", str(tmp_path / "run")]) == 0, "the run's checkpoints stay: --resume evaluates it"
