"""`experiments/mountaincar.py`: its rows keep the keys of the committed stores and build their ablations."""

import dataclasses
import json
import warnings

import numpy as np
import pytest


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


def test_measure_and_report_refuse_in_one_sentence_before_any_work(tmp_path, load_experiment):
    script = load_experiment("mountaincar")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(SystemExit, match=f"--results-dir {blocker / 'rows'}: {blocker} is a file, not a folder"):
        script.run_measure(script.Measure(seeds=2, eval_episodes=1, tables=("1",), results_dir=blocker / "rows"))
    with pytest.raises(SystemExit, match="^error: --seeds must be positive; got 0.$"):
        script.run_measure(script.Measure(seeds=0, eval_episodes=1, tables=("1",), results_dir=tmp_path / "no_seeds"))
    assert not (tmp_path / "no_seeds").exists()
    row = script.Row(0.0, 0.0, [0.0], [0.0], [0], 1.0, "cpu")
    store = tmp_path / "one_seed" / "mountaincar_rows.json"
    store.parent.mkdir()
    store.write_text(json.dumps({"settings": {"seeds": 1, "eval_episodes": 1, "seed": 0}, "rows": {"ppo/10/1": dataclasses.asdict(row)}}))
    with pytest.raises(SystemExit, match="holds rows of 1 seed; the intervals need 2 or more"):
        script.write_report(script.Report(results_dir=store.parent))
    assert sorted(path.name for path in store.parent.iterdir()) == ["mountaincar_rows.json"]
    # Cut short; a key of another version; a setting edited into a string.
    for damaged in (store.read_text()[:40], store.read_text().replace('"device"', '"card"'), store.read_text().replace('"seeds": 1', '"seeds": "1"')):
        store.write_text(damaged)
        with pytest.raises(SystemExit, match=f"^error: {store} does not read as this script's store of rows .*; restore it"):
            script.run_measure(script.Measure(seeds=1, eval_episodes=1, tables=("1",), results_dir=store.parent))


def test_a_report_where_no_seed_is_solved_says_so(tmp_path, load_experiment):
    script = load_experiment("mountaincar")
    rows = {key: dataclasses.asdict(script.Row(-1.0, -1.0, [-1.5, -0.5], [-1.0, -1.0], [0, 0], 1.0, "cpu")) for key in ("ppo/10/1", "cnap_b/10/1")}
    (tmp_path / "mountaincar_rows.json").write_text(json.dumps({"settings": {"seeds": 2, "eval_episodes": 1, "seed": 0}, "rows": rows}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's warning for the median of no seed.
        script.write_report(script.Report(results_dir=tmp_path))
    report = (tmp_path / "mountaincar.md").read_text()
    assert "the solved seeds' median is none (no such seed), the others' -1.0)" in report and "nan" not in report
