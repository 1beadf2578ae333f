"""`cnap_jax.stats`: the intervals every report gives."""

import numpy as np
import pytest

from cnap_jax import stats


def test_mean_and_iqm_are_the_point_estimates_inside_their_intervals():
    scores = np.random.default_rng(0).normal(1.0, 1.0, size=50)
    mean, iqm = stats.mean(scores, reps=500), stats.iqm(scores, reps=500)
    middle = np.sort(scores)[12:38]  # rliable's IQM trims 25% at each end: 12.5 of 50 runs.
    assert mean.value == pytest.approx(scores.mean())
    assert mean.low < mean.value < mean.high
    assert iqm.low < iqm.value < iqm.high
    assert abs(iqm.value - middle.mean()) < 0.05


def test_probability_of_improvement_orders_the_agents():
    rng = np.random.default_rng(1)
    better, worse = rng.normal(2.0, 1.0, 30), rng.normal(0.0, 1.0, 30)
    improvement = stats.probability_of_improvement(better, worse, reps=300)
    assert 0.8 < improvement.value <= 1.0 and improvement.low > 0.5
    assert stats.probability_of_improvement(worse, better, reps=300).value == pytest.approx(1 - improvement.value)
    assert stats.probability_of_improvement(better, better, reps=300).value == pytest.approx(0.5)


def test_success_rate_is_wilsons_interval():
    none = stats.success_rate(0, 50)
    assert (none.value, none.low) == (0.0, 0.0) and none.high == pytest.approx(0.0713, abs=1e-4)
    some = stats.success_rate(5, 50)
    assert some.value == 0.1 and (some.low, some.high) == pytest.approx((0.0435, 0.2136), abs=1e-4)
    assert stats.success_rate(50, 50).high == 1.0


@pytest.mark.parametrize("x, y, expected", [
    ((56, 70), (48, 80), (0.0524, 0.3339)),
    ((9, 10), (3, 10), (0.1705, 0.8090)),
    ((0, 10), (0, 20), (-0.1611, 0.2775)),
    ((10, 10), (0, 20), (0.6791, 1.0)),
])
def test_success_rate_difference_is_newcombes_hybrid_score_interval(x, y, expected):
    """Four of the worked examples of Newcombe (1998) for method 10, to his four decimals."""
    difference = stats.success_rate_difference(*x, *y)
    assert difference.value == pytest.approx(x[0] / x[1] - y[0] / y[1])
    assert (difference.low, difference.high) == pytest.approx(expected, abs=1e-4)


def test_bad_shapes_are_refused_with_a_sentence():
    with pytest.raises(ValueError, match="at least two runs"):
        stats.mean(np.array([1.0]))
    with pytest.raises(ValueError, match="same tasks"):
        stats.probability_of_improvement(np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="successes"):
        stats.success_rate(3, 2)


def test_intervals_are_the_same_each_time_and_leave_numpy_s_global_generator_alone():
    x, y = np.array([30.0, 35, 37, 40, 44]), np.array([20.0, 25, 40, 41, 50])
    np.random.seed(7)
    expected_draw = np.random.rand()
    np.random.seed(7)
    first = (stats.mean(x, reps=500), stats.probability_of_improvement(x, y, reps=500))
    assert np.random.rand() == expected_draw
    assert (stats.mean(x, reps=500), stats.probability_of_improvement(x, y, reps=500)) == first
