"""The TPO phase's readings side by side over every seed set they ran on: per set and pooled,
P(TPO > PPO) over all pairs of seeds and the twins TPO wins, for the deterministic policy's
final `eval/return` and for `train/return` (in TPO's branch, the search's play).

  python experiments/seed_sets.py experiments/ablations/seed_sets.json

The JSON maps reading -> task -> the results folders (`tpo_jax.sweep report`'s input) that hold
that task's pair runs; each folder's vmapped runs are its seed sets. A task's "goal" column
counts the sets where the policy has P >= 0.75 and at least 4/5 twins and the search's play
P >= 0.75 (issue 19's goal on one set).
"""

from __future__ import annotations

import json
import sys

import numpy as np

from tpo_jax import report, stats


def twin_arrays(folders: list[str], env: str, metric: str) -> dict[tuple, np.ndarray]:
  """seed set -> [n, 2] (PPO, TPO) finals of `metric`, the seeds of every finished pair run; a
  seed set that an earlier folder holds too (a rerun) is taken from the first."""
  sets: dict[tuple, list] = {}
  for folder in folders:
    found: dict[tuple, list] = {}
    for r in report.load_results(folder):
      finals = r.final(metric)
      if r.env == env and r.mode == "pair" and all(a in finals for a in report.ALGOS):
        found.setdefault(r.seed_set, []).append((finals["ppo"], finals["tpo"]))
    sets.update({s: v for s, v in found.items() if s not in sets})
  return {s: np.array(v) for s, v in sorted(sets.items())}


def p_and_twins(pairs: np.ndarray) -> tuple[float, int]:
  ppo, tpo = pairs[:, 0], pairs[:, 1]
  p = float(stats.probability_of_improvement([tpo[None], ppo[None]])[0])
  return p, int(np.sum(tpo > ppo))


def set_name(seed_set: tuple) -> str:
  return f"{seed_set[0]}-{seed_set[-1]}" if seed_set else "single"


def main(spec_path: str) -> None:
  with open(spec_path) as f:
    spec = json.load(f)
  print(
    "| reading | task | seed sets | policy P | policy twins | search's play P | its twins |"
    " goal met (sets) | pooled: policy P [95% CI] | policy twins | search's play P |"
  )
  print("|---|---|---|---|---|---|---|---|---|---|---|")
  for reading, tasks in spec.items():
    for env, folders in tasks.items():
      evals = twin_arrays(folders, env, report.EVAL_KEY)
      trains = twin_arrays(folders, env, report.RETURN_KEY)
      per_set = [(s, p_and_twins(evals[s]), p_and_twins(trains[s]), len(evals[s])) for s in evals]
      met = sum(pe >= 0.75 and te >= 0.8 * n and pt >= 0.75 for _, (pe, te), (pt, _), n in per_set)
      pooled_e, pooled_t = (
        np.concatenate(list(evals.values())),
        np.concatenate(list(trains.values())),
      )
      point, low, high = stats.bootstrap_ci(
        [pooled_e[:, 1], pooled_e[:, 0]], stats.probability_of_improvement
      )
      (_, twins), (p_train, _) = p_and_twins(pooled_e), p_and_twins(pooled_t)
      join = lambda xs: " · ".join(xs)
      print(
        f"| {reading} | {env} | {join(set_name(s) for s, *_ in per_set)}"
        f" | {join(f'{pe:.2f}' for _, (pe, _), _, _ in per_set)}"
        f" | {join(f'{te}/{n}' for _, (_, te), _, n in per_set)}"
        f" | {join(f'{pt:.2f}' for _, _, (pt, _), _ in per_set)}"
        f" | {join(f'{tt}/{n}' for _, _, (_, tt), n in per_set)}"
        f" | {met}/{len(per_set)} | {point:.2f} [{low:.2f}, {high:.2f}]"
        f" | {twins}/{len(pooled_e)} | {p_train:.2f} |"
      )


if __name__ == "__main__":
  main(sys.argv[1])
