"""Phases say when they start and how long they took; durations read as a person would write them."""

from cnap_jax.progress import format_duration, phase


def test_phases_say_how_long_they_take(capsys):
    with phase("compiling"):
        pass
    assert capsys.readouterr().err == "compiling...\ncompiling: 0 s\n"
    assert [format_duration(seconds) for seconds in (42, 725, 12000)] == ["42 s", "12 min 5 s", "3 h 20 min"]
