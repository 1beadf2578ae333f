"""Phases say when they start and how long they took; durations read as a person would write them; compile_time counts compilation, PhaseSeconds keeps it apart; use_compilation_cache keeps a cache already set."""

import time

import jax
import jax.numpy as jnp
import pytest

from cnap_jax.progress import CompileTime, PhaseSeconds, compile_time, format_duration, phase, use_compilation_cache


def test_phases_say_how_long_they_take(capsys):
    with phase("compiling"):
        pass
    assert capsys.readouterr().err == "compiling...\ncompiling: 0 s\n"
    assert [format_duration(seconds) for seconds in (42, 725, 12000)] == ["42 s", "12 min 5 s", "3 h 20 min"]


def test_compile_time_sees_a_new_program_and_not_a_compiled_one():
    @jax.jit
    def program(x):
        return jnp.tanh(x) @ x.T

    with compile_time() as first:
        program(jnp.ones((8, 8))).block_until_ready()
    with compile_time() as again:
        program(jnp.ones((8, 8))).block_until_ready()
    assert first.seconds > 0 and len(first.spans) >= 3  # traced, lowered, compiled
    assert again.seconds == 0 and again.spans == [] and again.cache_hits == 0


def test_compile_time_counts_overlapping_spans_once():
    assert CompileTime(spans=[(1.0, 3.0), (0.0, 2.0), (5.0, 6.0), (5.5, 5.75)]).seconds == 4.0


def test_phase_seconds_keep_compilation_apart_and_count_a_phase_that_raises():
    @jax.jit
    def program(x):
        return jnp.sin(x) * 3.0

    phases = PhaseSeconds()
    start = time.perf_counter()
    with phases.timed("train"):
        program(jnp.ones(5)).block_until_ready()
    compiled = phases.compile_seconds
    with pytest.raises(KeyboardInterrupt), phases.timed("train"):
        time.sleep(0.2)
        raise KeyboardInterrupt
    wall = time.perf_counter() - start
    assert compiled > 0 and phases.compile_seconds == compiled, "the second block made no program"
    assert phases.running["train"] >= 0.2
    assert phases.running["train"] + compiled == pytest.approx(wall, abs=0.01), "each second counts once: to the phase or to compiling"


def test_use_compilation_cache_sets_a_folder_only_where_none_is_set(tmp_path):
    session_cache = jax.config.jax_compilation_cache_dir  # conftest's, through JAX_COMPILATION_CACHE_DIR
    assert session_cache
    assert use_compilation_cache(tmp_path / "runs" / "jax_cache") == session_cache
    assert jax.config.jax_compilation_cache_dir == session_cache
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert use_compilation_cache(tmp_path / "runs" / "jax_cache") == str(tmp_path / "runs" / "jax_cache")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "runs" / "jax_cache")
    finally:
        jax.config.update("jax_compilation_cache_dir", session_cache)
