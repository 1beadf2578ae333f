"""`cnap_jax.runs.provenance`: the commit it records is this checkout's, and a folder that is not a checkout's top says unknown."""

import subprocess

from cnap_jax.runs.provenance import CHECKOUT, code_version, machine


def test_the_code_version_is_this_checkouts_commit():
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=CHECKOUT, capture_output=True, text=True)
    if head.returncode != 0:
        assert code_version() == "unknown", "a copy without git reports no commit"
        return
    assert code_version().removesuffix("+changes") == head.stdout.strip()
    assert machine()["code"] == code_version()


def test_a_folder_inside_a_checkout_but_not_its_top_reports_no_commit(tmp_path):
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    inside = tmp_path / "site-packages"
    inside.mkdir()
    assert code_version(inside) == "unknown", "a package installed inside another repository must not report its commit"
    assert code_version(tmp_path / "missing") == "unknown"
