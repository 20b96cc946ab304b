"""Per-seed finals of the hopper screens beside this file: every branch of the named specs' jsonl
(by default the key-39 screens, which share one PPO prefix; `lambda_key40` has its own).

python experiments/ablations/hopper/summary.py [SPEC ...]
"""

import glob
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def fmt(values, digits=0):
  return " / ".join(f"{v:.{digits}f}" for v in values)


KEY_39 = ("signal", "sigma", "candidates")


def main(specs=KEY_39) -> None:
  rows = {}
  for path in sorted(glob.glob(os.path.join(HERE, "*.jsonl"))):
    if os.path.basename(path).split(".")[0] not in specs:
      continue
    with open(path) as f:
      for line in f:
        row = json.loads(line)
        rows.setdefault(row["branch"], []).append(row)
  print(
    "| branch | train/return (seed 0 / 1) | policy eval/return | at sigma 0.3 | policy at it 263 |"
    " policy std, first → last | played child's visits |"
  )
  print("|---|---|---|---|---|---|---|")
  for branch, rs in rows.items():
    finals = [r for r in rs if "eval" in r]
    if not finals:
      continue
    final, mid = finals[-1], [r for r in rs if "eval_at" in r]
    std = [r.get("tpo/policy_std") or r.get("ppo/policy_std") for r in rs]
    visits = final.get("search/chosen_visits")
    print(
      f"| {branch} | {fmt(final['train/return'])} | {fmt(final['eval'])} "
      f"| {fmt(final.get('eval_sigma', []))} | {fmt(mid[0]['eval_at']) if mid else '–'} "
      f"| {fmt(std[0], 2)} → {fmt(std[-1], 2)} | {fmt(visits, 1) if visits else '–'} |"
    )


if __name__ == "__main__":
  main(tuple(sys.argv[1:]) or KEY_39)
