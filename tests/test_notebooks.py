"""Runs every notebook in notebooks/ with tiny settings (CNAP_NOTEBOOK_SMOKE=1), so they cannot rot."""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat", reason="notebook tests need the notebooks extra")
nbclient = pytest.importorskip("nbclient", reason="notebook tests need the notebooks extra")

from cnap_jax.executors import SHIPPED_EXECUTORS  # noqa: E402
from cnap_jax.gnn_executor.storage import default_executor_root  # noqa: E402

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
needs_shipped_executors = pytest.mark.skipif(
    not all((default_executor_root() / name / "manifest.json").exists() for name in SHIPPED_EXECUTORS),
    reason="the shipped executors (cnap_jax/executors/) are missing; python -m cnap_jax.pretrain builds them",
)


def run_notebook(name: str, workdir: Path, monkeypatch) -> list:
    """Executes a notebook in `workdir` at its smoke sizes; returns its outputs, cell by cell."""
    monkeypatch.setenv("CNAP_NOTEBOOK_SMOKE", "1")  # The kernel inherits this process's environment.
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(workdir)}})
    client.execute()
    return [cell.get("outputs", []) for cell in notebook.cells]


def texts(outputs: list) -> str:
    return "".join(output.get("text", "") for cell in outputs for output in cell if output.get("output_type") == "stream")


def images(outputs: list) -> int:
    return sum("image/png" in output.get("data", {}) for cell in outputs for output in cell)


def test_notebooks_start_with_the_install_cell():
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        first_code = next(cell for cell in nbformat.read(path, as_version=4).cells if cell.cell_type == "code")
        assert "pip" in first_code.source and 'find_spec("cnap_jax")' in first_code.source, path.name


@pytest.mark.slow  # About 70 s; 02 is the notebook of the default suite.
@needs_shipped_executors
def test_quickstart_notebook(tmp_path, monkeypatch):
    outputs = run_notebook("01_quickstart.ipynb", tmp_path, monkeypatch)
    printed = texts(outputs)
    assert "last_step_accuracy" in printed  # The executor's held-out metrics.
    assert printed.count("eval/greedy_return:") >= 4  # Training and evaluate, for PPO and CNAP.
    assert images(outputs) == 3  # Learning curves and two frame strips.
    assert (tmp_path / "runs" / "mountaincar-cnap" / "checkpoints").is_dir()


def test_executor_notebook(tmp_path, monkeypatch):
    outputs = run_notebook("02_executor.ipynb", tmp_path, monkeypatch)
    printed = texts(outputs)
    assert "teacher_forced: accuracy" in printed and "rollout: accuracy" in printed
    assert images(outputs) == 3  # Training loss, accuracy per step, the planning tree.


@pytest.mark.slow  # About 9 minutes on a 2-core CPU.
@needs_shipped_executors
def test_mujoco_notebook(tmp_path, monkeypatch):
    outputs = run_notebook("03_mujoco.ipynb", tmp_path, monkeypatch)
    printed = texts(outputs)
    assert "MuJoCo rendering backend:" in printed
    assert (tmp_path / "humanoid.png").exists()
    assert (tmp_path / "humanoid.mp4").exists() or "MuJoCo cannot render here" in printed
