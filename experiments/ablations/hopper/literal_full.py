"""Test 2 at full length: continued PPO, the literal reading and its placebo over the TPO phase.

    python experiments/ablations/hopper/literal_full.py [--copy RUNS]

The three branches of seeds 0-4 from the 1M pair's switch checkpoint (the screens' README says
how they were trained): PPO is the pair's own PPO branch (experiments/results/mujoco/hopper_cpu/),
the literal reading and its placebo are the train.py runs in
experiments/results/mujoco/hopper_cpu_literal/{literal,placebo}/ (--copy RUNS copies their
config.json, metrics.jsonl and final_metrics.json from RUNS/hopper-cpu-{literal,placebo}-s0/
first). Writes there `table.md` (per seed at the first evaluation after the switch and at the
end, and the rule's verdict) and `curves.png` (train/return, the policy's eval/return and its
std, mean over seeds). The final policies at a common σ come from `experiments/common_sigma.py`
(its rows in that folder's `common_sigma.jsonl`, read when present).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil

import numpy as np

from tpo_jax.stats import probability_of_improvement

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(HERE)))
PPO = os.path.join(
  ROOT, "experiments/results/mujoco/hopper_cpu/hopper/base/seeds0_1_2_3_4/ppo/metrics.jsonl"
)
OUT = os.path.join(ROOT, "experiments/results/mujoco/hopper_cpu_literal")
ARMS = {"ppo": PPO} | {a: os.path.join(OUT, a, "metrics.jsonl") for a in ("literal", "placebo")}
SEEDS, SWITCH, FIRST_EVAL, END = 5, 244, 293, 488


def _rows(path: str) -> dict[int, dict]:
  with open(path) as f:
    rows = [json.loads(line) for line in f]
  return {int(r["train/iteration"]): r for r in rows if int(r["train/iteration"]) >= SWITCH}


def _seeds(row: dict | None, key: str) -> np.ndarray | None:
  if row is None or f"{key}/seed0" not in row:
    return None
  return np.array([row[f"{key}/seed{i}"] for i in range(SEEDS)])


def _p(x: np.ndarray, y: np.ndarray) -> float:
  return float(probability_of_improvement([x[None], y[None]])[0])


def _vs(x: np.ndarray, y: np.ndarray) -> str:
  """ "P, twins": P(x > y) over all pairs of seeds, and seeds above the same seed of y."""
  return f"{_p(x, y):.2f}, {int(np.sum(x > y))}/{SEEDS}"


def _per_seed(x) -> str:
  return " / ".join(f"{v:.0f}" for v in x)


def _std(row: dict) -> float:
  return row.get("tpo/policy_std", row.get("ppo/policy_std", float("nan")))


def main(argv: list[str] | None = None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--copy", metavar="RUNS", help="copy the TPO runs' metrics.jsonl from RUNS first")
  args = p.parse_args(argv)
  if args.copy:
    for arm in ("literal", "placebo"):
      os.makedirs(os.path.join(OUT, arm), exist_ok=True)
      for name in ("config.json", "metrics.jsonl", "final_metrics.json"):
        source = os.path.join(args.copy, f"hopper-cpu-{arm}-s0", name)
        if os.path.exists(source):
          shutil.copy(source, os.path.join(OUT, arm, name))
  rows = {arm: _rows(path) for arm, path in ARMS.items()}
  last = min(max(r) for r in rows.values())
  at = {"first": FIRST_EVAL, "end": min(END, last)}
  lines = [
    f"# Test 2 at full length (seeds 0-4, S = K = 8, iterations {SWITCH + 1}-{at['end']})",
    "",
    "Per seed 0-4; P(arm > PPO) over all pairs of seeds; twins: seeds above the same seed's PPO.",
    "",
    "| arm | iteration | train/return | P, twins | policy eval/return | P, twins | policy std |",
    "|---|---|---|---|---|---|---|",
  ]
  verdict = {}
  for arm in ARMS:
    for label, it in at.items():
      row, base = rows[arm].get(it), rows["ppo"].get(it)
      cells = []
      for key in ("train/return", "eval/return"):
        x, y = _seeds(row, key), _seeds(base, key)
        if x is None:
          cells += ["–", "–"]
          continue
        verdict[(arm, label, key)] = _p(x, y)
        cells += [_per_seed(x), _vs(x, y)]
      std = f"{_std(row):.3f}" if row else "–"
      lines.append(f"| {arm} | {it} | " + " | ".join(cells) + f" | {std} |")
  lines += [
    "",
    "Post hoc (not in the rule): each TPO arm at the iteration where its mean train/return peaks.",
    "",
    "| arm | iteration | train/return | P, twins | PPO's train/return there |",
    "|---|---|---|---|---|",
  ]
  for arm in ("literal", "placebo"):
    peak = max(rows[arm], key=lambda i: rows[arm][i]["train/return"])
    x, y = _seeds(rows[arm][peak], "train/return"), _seeds(rows["ppo"][peak], "train/return")
    lines.append(f"| {arm} | {peak} | {_per_seed(x)} | {_vs(x, y)} | {_per_seed(y)} |")
  lines += ["", "The rule (the screens' README, written before the runs):", ""]
  for arm in ("literal", "placebo"):
    a = max(
      verdict.get((arm, "first", "train/return"), 0), verdict.get((arm, "end", "train/return"), 0)
    )
    b = verdict.get((arm, "end", "eval/return"))
    lines.append(
      f"- {arm}: (a) train/return P ≥ 0.75 at {FIRST_EVAL} or the end: "
      f"{'yes' if a >= 0.75 else 'no'} (best P {a:.2f}); (b) policy P ≤ 0.5 at the end: "
      + ("–" if b is None else f"{'yes' if b <= 0.5 else 'no'} (P {b:.2f})")
    )
  sigma_rows = os.path.join(OUT, "common_sigma.jsonl")
  if os.path.exists(sigma_rows):
    lines += ["", "Final policies on 128 common episodes (`experiments/common_sigma.py`):", ""]
    lines += [
      "| branch | mean action, per seed | mean | P, twins | σ = 0.3, per seed | mean | P, twins |",
      "|---|---|---|---|---|---|---|",
    ]
    with open(sigma_rows) as f:
      for line in f:
        r = json.loads(line)
        cells = [
          _per_seed(r["returns"][s])
          + f" | {np.mean(r['returns'][s]):.0f} | {r['vs_first'][s][0]:.2f}, {r['vs_first'][s][1]}"
          for s in ("0.0", "0.3")
        ]
        lines.append(f"| {r['branch']} | " + " | ".join(cells) + " |")
  text = "\n".join(lines) + "\n"
  with open(os.path.join(OUT, "table.md"), "w") as f:
    f.write(text)
  print(text)
  _plot(rows, os.path.join(OUT, "curves.png"))


def _plot(rows: dict, path: str) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, 3, figsize=(15, 4))
  for arm, series in rows.items():
    its = sorted(series)
    axes[0].plot(its, [series[i]["train/return"] for i in its], label=arm)
    evals = [i for i in its if "eval/return" in series[i]]
    values = [series[i]["eval/return"] for i in evals]
    if arm != "ppo" and SWITCH in rows["ppo"]:  # every arm starts from PPO's switch checkpoint
      evals, values = [SWITCH, *evals], [rows["ppo"][SWITCH]["eval/return"], *values]
    axes[1].plot(evals, values, marker="o", label=arm)
    axes[2].plot(its, [_std(series[i]) for i in its], label=arm)
  titles = (
    "train/return (TPO arms: the search's play)",
    "policy eval/return (its mean)",
    "policy std",
  )
  for ax, title in zip(axes, titles, strict=True):
    ax.set_title(title)
    ax.set_xlabel("iteration (2048 env steps per seed)")
    ax.legend()
  fig.suptitle("hopper, seeds 0-4 (mean), from the 1M pair's switch; S = K = 8, solver 1 / 4, CPU")
  fig.tight_layout()
  fig.savefig(path, dpi=100)


if __name__ == "__main__":
  main()
