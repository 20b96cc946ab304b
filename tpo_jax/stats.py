"""Aggregate statistics over runs (numpy only): the estimators of Agarwal et al. 2021, "rliable".

IQM, stratified-bootstrap percentile CIs and the probability of improvement, as `report.py`'s
tables use them.
"""

from __future__ import annotations

import numpy as np

BOOTSTRAP_REPS = 2000


def iqm(scores: np.ndarray, axis: int = -1) -> np.ndarray:
  """Interquartile mean: the mean of the middle 50%, as scipy's trim_mean(scores, 0.25)."""
  x = np.sort(scores, axis=axis)
  n = x.shape[axis]
  cut = int(0.25 * n)
  return np.take(x, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def bootstrap_ci(
  groups: list[np.ndarray],
  statistic,
  reps: int = BOOTSTRAP_REPS,
  seed: int = 0,
  level: float = 0.95,
) -> tuple[float, float, float]:
  """(point, low, high): a percentile CI from a stratified bootstrap.

  Each group (one env's seeds; for a comparison, one algorithm's) is resampled with replacement
  on its own, so every resample keeps the same number of runs per env. `statistic` maps a list
  of [R, n_g] arrays (R resamples) to [R].
  """
  rng = np.random.default_rng(seed)
  samples = [g[rng.integers(0, len(g), (reps, len(g)))] for g in groups]
  stats = statistic(samples)
  tail = 100 * (1 - level) / 2
  low, high = np.percentile(stats, [tail, 100 - tail])
  return float(statistic([g[None] for g in groups])[0]), float(low), float(high)


def pooled_iqm(samples: list[np.ndarray]) -> np.ndarray:
  return iqm(np.concatenate(samples, axis=1), axis=1)


def pooled_mean(samples: list[np.ndarray]) -> np.ndarray:
  return np.concatenate(samples, axis=1).mean(axis=1)


def probability_of_improvement(samples: list[np.ndarray]) -> np.ndarray:
  """P(X > Y) (ties count half), averaged over envs; samples are [x_env1.., y_env1..]."""
  half = len(samples) // 2
  per_env = [
    (x[:, :, None] > y[:, None, :]).mean((1, 2))
    + 0.5 * (x[:, :, None] == y[:, None, :]).mean((1, 2))
    for x, y in zip(samples[:half], samples[half:], strict=True)
  ]
  return np.mean(per_env, axis=0)
