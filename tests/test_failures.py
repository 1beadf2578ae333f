"""Each expected failure of `python -m cnap_jax.train` ends in one sentence, without a traceback."""

import contextlib
import errno
import importlib.util
import os
import shutil
import subprocess
import warnings

import jax
import pytest

from cnap_jax import cli
from cnap_jax.failures import describe, quiet_library_noise
from cnap_jax.runs import training_run
from cnap_jax.training import chunked
from tiny_runs import NUM_UPDATES, TINY_ARGS, final_state, problem_lines, saved_steps

OUT_OF_MEMORY = "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 58341601712 bytes."


@contextlib.contextmanager
def mounted_tmpfs(path, options: str):
    """A small tmpfs mounted at `path` with mount `options` (needs root: skipped otherwise)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a file system needs root")
    path.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)]).returncode != 0:
        pytest.skip("mount is not permitted here")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=True)


def test_a_full_disk_says_so_once_and_the_run_resumes_when_space_is_freed(tmp_path, capfd):
    # Three checkpoints of the tiny run and its logs take about 400 kB: whenever orbax removes
    # the oldest of four, the disk fills before the run ends (at 600 kB it could finish).
    with mounted_tmpfs(tmp_path / "disk", "size=400k") as disk:
        capfd.readouterr()
        assert cli.main([*TINY_ARGS, "--out", str(disk), "--name", "run"]) == 1
        lines = problem_lines(capfd.readouterr().err)
        run_dir = disk / "run"
        assert len(lines) == 1, lines
        assert lines[0].startswith("error: the disk is full: writing ") and f" to {run_dir / 'checkpoints'} did not complete." in lines[0]
        assert lines[0].endswith(f"continue with: python -m cnap_jax.train --resume {run_dir}")
        kept = max(saved_steps(run_dir))
        subprocess.run(["mount", "-o", "remount,size=50m", str(disk)], check=True)
        assert cli.main(["--resume", str(run_dir)]) == 0
        assert f"resuming {run_dir} from checkpoint {kept} " in capfd.readouterr().out
        assert int(final_state(run_dir).update[0]) == 30


def test_a_read_only_out_is_refused_before_anything_runs(tmp_path, capsys):
    with mounted_tmpfs(tmp_path / "readonly", "ro,size=1m") as readonly:
        assert cli.main([*TINY_ARGS, "--out", str(readonly / "runs")]) == 2
    assert capsys.readouterr().err == (
        f"error: --out {readonly / 'runs'}: {readonly} cannot be written (Read-only file system); "
        "choose another --out.\n"
    )


@pytest.mark.parametrize(
    "arguments, message",
    [
        (lambda tmp: ["--out", str(tmp / "file")], lambda tmp: f"error: --out {tmp / 'file'}: {tmp / 'file'} is a file, not a folder; choose another --out.\n"),
        (lambda tmp: ["--out", str(tmp / "file" / "runs")], lambda tmp: f"error: --out {tmp / 'file' / 'runs'}: {tmp / 'file'} is a file, not a folder; choose another --out.\n"),
        (lambda tmp: ["--resume", str(tmp / "missing")], lambda tmp: f"error: --resume {tmp / 'missing'}: there is no such folder.\n"),
        (
            lambda tmp: ["--resume", str(tmp / "not_a_run")],
            lambda tmp: f"error: {tmp / 'not_a_run'} holds no checkpoints/ folder: it is not a run folder of cnap_jax.train, or its run "
            "is still starting or stopped before its first checkpoint (then start it again with the command that made it).\n",
        ),
        (
            lambda tmp: ["--out", str(tmp / "runs"), "--name", "../elsewhere"],
            lambda tmp: "error: --name names a folder under --out; got '../elsewhere', which leaves it or is empty.\n",
        ),
        (
            lambda tmp: ["--agent", "cnap", "--executor", str(tmp)],
            lambda tmp: "error: agent.executor must be one of erdos_renyi, binary, cartpole_tree or the directory of a pretrained executor "
            f"(with its manifest.json); got '{tmp}', which holds no manifest.json.\n",
        ),
        (
            lambda tmp: ["--agent", "cnap", "--transition-coef", "inf"],
            lambda tmp: "error: agent.transition_coef must be finite and non-negative; got inf.\n",
        ),
        (
            lambda tmp: ["--gnn-steps", "2", "--sampler", "uniform"],
            lambda tmp: "error: agent.sampler, agent.gnn_steps only apply to the cnap agent; drop them or pass --agent cnap.\n",
        ),
    ],
    ids=["out-is-a-file", "out-under-a-file", "resume-missing", "resume-not-a-run", "name-outside-out", "executor-without-manifest", "infinite-coefficient", "cnap-flags-with-ppo"],
)
def test_bad_paths_and_settings_stop_with_one_sentence(tmp_path, capsys, arguments, message):
    (tmp_path / "file").write_text("")
    (tmp_path / "not_a_run").mkdir()
    assert cli.main([*TINY_ARGS, *arguments(tmp_path)]) == 2
    assert capsys.readouterr().err == message(tmp_path)
    assert sorted(path.name for path in tmp_path.rglob("*")) == ["file", "not_a_run"], "a refused command leaves no file or folder"


def test_a_run_refused_or_interrupted_before_its_first_checkpoint_leaves_no_folder_it_made(tmp_path, capsys, monkeypatch):
    out = tmp_path / "new" / "runs"
    assert cli.main([*TINY_ARGS, "--agent", "cnap", "--sampler", "expand_all", "--bins", "1100", "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith("error: agent.sampler expand_all would expand N^D = 1100^1 = 1100 actions per node")
    assert list(tmp_path.iterdir()) == [], "neither --out nor the folders above it stay"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "train_run", interrupted)
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path / "new" / ".." / "other" / "runs")]) == 130
    assert problem_lines(capsys.readouterr().err) == []
    assert list(tmp_path.iterdir()) == []


def test_a_corrupt_executor_folder_is_one_sentence_and_leaves_no_run(tmp_path, capsys):
    executor = tmp_path / "executor"
    executor.mkdir()
    (executor / "manifest.json").write_text('{"hidden": 50}')
    assert cli.main([*TINY_ARGS, "--agent", "cnap", "--executor", str(executor), "--out", str(tmp_path / "runs")]) == 2
    lines = problem_lines(capsys.readouterr().err)
    assert len(lines) == 1 and lines[0].startswith(f"error: The pretrained executor 'executor' in {executor} is missing or corrupt")
    assert not list((tmp_path / "runs").glob("*"))


@pytest.mark.skipif(importlib.util.find_spec("wandb") is not None, reason="wandb is installed")
def test_wandb_without_its_package_is_refused_before_the_run_starts(tmp_path, capsys):
    assert cli.main([*TINY_ARGS, "--wandb", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == "error: --wandb needs the wandb package: pip install wandb, or drop --wandb.\n"
    assert not list(tmp_path.iterdir())


def test_settings_given_beside_resume_alone_are_refused_not_ignored(tmp_path, capsys):
    assert cli.main(["--resume", str(tmp_path), "--seeds", "3", "--agent", "cnap"]) == 2
    assert capsys.readouterr().err == ("error: --agent, --seeds would be ignored: --resume alone keeps the run's settings; drop them, "
                                       "or add --env to check them against the run's.\n")


def test_a_name_too_long_for_the_file_system_is_refused_before_any_folder_is_made(tmp_path, capsys):
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path / "runs"), "--name", "n" * 300]) == 2
    assert capsys.readouterr().err.startswith("error: --name's folder names may have at most ")
    assert not (tmp_path / "runs").exists()
    assert cli.main(["--resume", str(tmp_path / ("n" * 300))]) == 1
    assert capsys.readouterr().err.endswith("File name too long. Nothing of the run was kept; once that is fixed, run the command again.\n")


@pytest.mark.parametrize("with_env", [False, True], ids=["alone", "with-env"])
def test_a_new_runs_folder_flags_beside_resume_are_refused_not_ignored(tmp_path, capsys, with_env):
    settings = TINY_ARGS if with_env else []
    assert cli.main([*settings, "--resume", str(tmp_path), "--out", str(tmp_path / "elsewhere"), "--name", "other"]) == 2
    assert capsys.readouterr().err == (f"error: --out and --name name a new run's folder, and --resume continues {tmp_path} "
                                       "where it is; drop them.\n")
    assert not (tmp_path / "elsewhere").exists()


@pytest.mark.parametrize(
    "module, failing", [(training_run, "make_layout"), (chunked, "compile_chunk")], ids=["before-initialization", "compiling-the-chunk"]
)
def test_out_of_memory_in_xla_is_one_sentence_and_leaves_no_folder(tmp_path, capsys, monkeypatch, module, failing):
    def exhausted(*args, **kwargs):
        raise jax.errors.JaxRuntimeError(OUT_OF_MEMORY)

    monkeypatch.setattr(module, failing, exhausted)
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run"]) == 1
    assert problem_lines(capsys.readouterr().err) == [
        "error: the device ran out of memory (58.3 GB requested); lower --num-envs, --unroll-length or --seeds "
        "(or --minibatches' minibatch size by raising --minibatches). Nothing of the run was kept; once that is fixed, run the command again."
    ]
    assert not (tmp_path / "run").exists(), "a run that never started should not block its name"
    with pytest.raises(jax.errors.JaxRuntimeError):
        cli.main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run", "--debug"])


def test_unexpected_errors_keep_their_traceback():
    assert describe(KeyError("seed")) is None
    assert describe(OSError(30, "Read-only file system", "/runs/x")) == "/runs/x is on a read-only file system; choose a writable place for it."
    # A library's OSError without errno or path (orbax's missing _METADATA) is its own sentence, with one period.
    assert describe(FileNotFoundError("Metadata file (named _METADATA) does not exist at /runs/x/params.")) == (
        "Metadata file (named _METADATA) does not exist at /runs/x/params."
    )


def test_a_compilation_cache_entry_jax_cannot_read_or_write_is_one_line(capsys):
    jax_message = "Error reading persistent compilation cache entry for 'jit_run_chunk': error: Error -3 while decompressing data"
    write_message = "Error writing persistent compilation cache entry for 'jit_run_chunk': OSError: [Errno 28] No space left on device"
    with warnings.catch_warnings(record=True) as others, quiet_library_noise():
        warnings.simplefilter("always")
        warnings.warn_explicit(jax_message, UserWarning, "jax/_src/compiler.py", 782)
        warnings.warn_explicit(write_message, UserWarning, "jax/_src/compiler.py", 833)
        warnings.warn_explicit("another library's warning", UserWarning, "somewhere.py", 1)
    folder = jax.config.jax_compilation_cache_dir
    assert capsys.readouterr().err.splitlines() == [
        f"warning: {jax_message}; the program is compiled instead, at every run until {folder} is deleted.",
        f"warning: {write_message}; the run goes on, and the next one compiles this program again."]
    assert [str(warning.message) for warning in others] == ["another library's warning"]


def test_a_compilation_cache_that_is_a_file_is_named_as_such(tmp_path, capsys):
    cache = tmp_path / "cache"
    cache.write_text("")
    message = "Error reading persistent compilation cache entry for 'jit_run_chunk': FileExistsError: [Errno 17] File exists"
    previous = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(cache))
    try:
        with warnings.catch_warnings(), quiet_library_noise():
            warnings.simplefilter("always")
            warnings.warn_explicit(message, UserWarning, "jax/_src/compiler.py", 782)
    finally:
        jax.config.update("jax_compilation_cache_dir", previous)
    assert capsys.readouterr().err == (f"warning: {message}; the compilation cache {cache} is a file, not a folder, so no program "
                                       "is kept: move that file away, set JAX_COMPILATION_CACHE_DIR to a folder, or pass --no-compilation-cache.\n")


def test_a_metrics_log_that_cannot_open_closes_the_checkpointer_and_is_one_sentence(tmp_path, capsys, monkeypatch):
    closed = []
    monkeypatch.setattr(training_run.RunCheckpointer, "close", lambda self: closed.append(self.directory))

    def unwritable(run_dir, *args):
        raise PermissionError(errno.EACCES, "Permission denied", str(run_dir / "metrics.csv"))

    monkeypatch.setattr(training_run, "RunLogger", unwritable)
    assert cli.main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run"]) == 1
    assert problem_lines(capsys.readouterr().err) == [f"error: no permission to write {tmp_path / 'run' / 'metrics.csv'}; choose a writable place "
                                                      "for it. Nothing of the run was kept; once that is fixed, run the command again."]
    assert closed == [tmp_path / "run" / "checkpoints"]


def test_a_damaged_metrics_log_is_one_sentence_on_resume_and_the_checkpoints_stay(tmp_path, reference_run, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    (run_dir / "eval.json").unlink()  # Resumable: it stopped after its last checkpoint, before its evaluation.
    metrics = run_dir / "metrics.csv"
    metrics.write_text(metrics.read_text().replace("seed,update", "sed,update", 1))
    capsys.readouterr()
    assert cli.main(["--resume", str(run_dir)]) == 2
    assert problem_lines(capsys.readouterr().err) == [
        f"error: {metrics} is damaged (its first line is not a header that begins with seed,update); move it aside and resume "
        f"again, which logs the updates after {NUM_UPDATES} to a new one."]
    assert saved_steps(run_dir)[-1] == NUM_UPDATES
    metrics.rename(run_dir / "metrics.damaged.csv")
    assert cli.main(["--resume", str(run_dir)]) == 0
    assert (run_dir / "eval.json").exists()
