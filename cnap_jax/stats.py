"""Statistics for comparing agents over seeds: rliable's stratified bootstrap intervals.

Every comparison in `experiments/` goes through this module, so that every report gives
the same kind of interval (95%, percentile stratified bootstrap over runs, as rliable's
`get_interval_estimates` computes it; Agarwal et al., 2021). Scores are arrays of shape
`[R, T]`: R runs (seeds) of T tasks (environments); one task is `[R, 1]`.

The bootstrap's random state is fixed (`SEED`), so that a report is the same each time it
is written from the same scores.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
from rliable import library, metrics

SEED = 0
"""Seed of the bootstrap's random state."""
REPS = 5_000
"""Bootstrap replications: the intervals' ends move by about 0.01 of the spread between runs of
5,000 and 50,000 (rliable's default), and probability_of_improvement, the slow one, takes 6 s
for 50 x 50 runs on one CPU core."""
Z_95 = 1.959963984540054
"""The standard normal's 97.5% quantile."""


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A point estimate and its 95% confidence interval."""

    value: float
    """The point estimate."""
    low: float
    """Lower end of the interval."""
    high: float
    """Upper end of the interval."""

    def text(self, digits: int = 2) -> str:
        """`value [low, high]`, rounded to `digits` decimals."""
        return f"{self.value:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def as_runs_by_tasks(scores: np.ndarray) -> np.ndarray:
    """`[R]` or `[R, T]` scores as a float `[R, T]` array."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim == 1:
        scores = scores[:, None]
    if scores.ndim != 2 or scores.shape[0] < 2:
        raise ValueError(f"scores must be [runs, tasks] with at least two runs; got shape {scores.shape}.")
    return scores


def _bootstrap(scores: np.ndarray | list[np.ndarray], aggregate, reps: int) -> Estimate:
    # rliable's StratifiedBootstrap draws its resamples from numpy's global generator, not from
    # the random_state it is given: seed that too, and put it back after.
    global_state = np.random.get_state()
    np.random.seed(SEED)
    try:
        return _seeded_bootstrap(scores, aggregate, reps)
    finally:
        np.random.set_state(global_state)


def _seeded_bootstrap(scores: np.ndarray | list[np.ndarray], aggregate, reps: int) -> Estimate:
    with warnings.catch_warnings():
        # rliable hands arch a RandomState, which arch deprecates; the numbers are the same.
        warnings.simplefilter("ignore", FutureWarning)
        points, intervals = library.get_interval_estimates(
            {"scores": scores}, lambda *x: np.array([aggregate(*x)]), reps=reps,
            random_state=np.random.RandomState(SEED),
        )
    (value,), ((low,), (high,)) = points["scores"], intervals["scores"]
    return Estimate(float(value), float(low), float(high))


def mean(scores: np.ndarray, reps: int = REPS) -> Estimate:
    """The mean over runs and tasks, with its bootstrap interval."""
    return _bootstrap(as_runs_by_tasks(scores), metrics.aggregate_mean, reps)


def iqm(scores: np.ndarray, reps: int = REPS) -> Estimate:
    """The interquartile mean (the mean of the middle 50% of runs), with its bootstrap interval."""
    return _bootstrap(as_runs_by_tasks(scores), metrics.aggregate_iqm, reps)


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray, reps: int = REPS) -> Estimate:
    """P(X > Y): the chance that a run of X beats a run of Y on a task (ties count half),
    averaged over tasks, with its bootstrap interval (runs of X and Y resampled apart)."""
    x, y = as_runs_by_tasks(scores_x), as_runs_by_tasks(scores_y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"X and Y must have the same tasks; got shapes {x.shape} and {y.shape}.")
    return _bootstrap([x, y], metrics.probability_of_improvement, reps)


def success_rate(successes: int, trials: int) -> Estimate:
    """The fraction `successes / trials` with its Wilson score interval.

    Wilson's rather than a bootstrap's: a bootstrap of 0 successes in 50 gives [0, 0], which
    claims a certainty that 50 trials cannot give.
    """
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1; got {successes} of {trials}.")
    rate = successes / trials
    spread = Z_95 * math.sqrt(rate * (1 - rate) / trials + Z_95**2 / (4 * trials**2))
    centre = rate + Z_95**2 / (2 * trials)
    scale = 1 + Z_95**2 / trials
    low, high = (centre - spread) / scale, (centre + spread) / scale
    # At 0 or all successes one end is the rate itself, up to rounding.
    return Estimate(rate, 0.0 if successes == 0 else low, 1.0 if successes == trials else high)


def success_rate_difference(successes_x: int, trials_x: int, successes_y: int, trials_y: int) -> Estimate:
    """The difference of two success rates, X's minus Y's, with Newcombe's hybrid score interval.

    Built from each rate's Wilson interval (Newcombe, 1998, method 10), so that it keeps its
    coverage where a rate is 0 or 1, as solved-seed rates often are, and where a Wald interval
    of the difference would shrink to a point.
    """
    x, y = success_rate(successes_x, trials_x), success_rate(successes_y, trials_y)
    difference = x.value - y.value
    below = math.hypot(x.value - x.low, y.high - y.value)
    above = math.hypot(x.high - x.value, y.value - y.low)
    return Estimate(difference, difference - below, difference + above)
