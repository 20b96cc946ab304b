"""`python -m tpo_jax.status` (the last step of `make report`): README.md's status table.

    .venv/bin/python -m tpo_jax.status           # rewrites the table between README.md's markers
    .venv/bin/python -m tpo_jax.status --check   # exit 1 where README.md's table is not current

One row per task: the paper's Table 3 (its "Avg." columns, PPO → TPO) beside our PPO and the two
actors of our TPO branch, the search's play (`train/return`, the paper's metric) and the
deterministic policy it leaves behind (`eval/return`), each with P(TPO > PPO) over all pairs of
seeds and the twins won. The figures are the IQMs of the committed results folders'
`report/report.json` (`python -m tpo_jax.sweep report` writes them); the settings (steps, S and K,
device, defaults) come from the folders' run.json files. Tasks of Table 3 without a folder here
are rows "not run yet". Nothing trains or compiles.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import math
import os
import sys

from tpo_jax import report as report_lib
from tpo_jax import results_index as index_lib

README = "README.md"
BEGIN = "<!-- status table: written by `make report` (tpo_jax/status.py); do not edit -->"
END = "<!-- end of status table -->"

# An actor is ahead of PPO where P(TPO > PPO) is at least AHEAD, behind where it is at most
# BEHIND, level between. A seed set of at least GOAL_SEEDS seeds meets the project's goal where
# the policy's P and the search's play's P are both at least AHEAD and the policy beats its own
# PPO twin on at least GOAL_TWINS of the seeds (4 of 5).
AHEAD = 0.75
BEHIND = 0.25
GOAL_SEEDS = 5
GOAL_TWINS = 0.8
PLAY, POLICY = report_lib.RETURN_KEY, report_lib.EVAL_KEY


@dataclasses.dataclass(frozen=True)
class Row:
  """One task's row: its results folder under experiments/results/, one whose runs have today's
  defaults or one under a group's superseded/ (its sweep.json names the change that replaced
  them)."""

  env: str
  folder: str


# The proving ground with today's defaults on the suite's two seed sets (reacher and the swing-up
# at S = K = 16, the width their goal is judged at), then the MuJoCo results committed so far.
ROWS = (
  Row("pendulum", "proving_ground/cpu_suite_replay2_bounded"),
  Row("mountaincar", "proving_ground/cpu_suite_replay2_bounded"),
  Row("point", "proving_ground/cpu_suite_point_replay2_bounded"),
  Row("reacher", "proving_ground/cpu_suite_mjx_s16_reacher_replay2_bounded"),
  Row("cartpole_swingup", "proving_ground/cpu_suite_mjx_s16_replay2_bounded"),
  Row("inverted_double_pendulum", "proving_ground/cpu_suite_mjx_idp_replay2_bounded"),
  Row("hopper", "mujoco/hopper_cpu"),
  Row("hopper", "mujoco/hopper_h200"),
  Row("hopper", "mujoco/superseded/hopper_cpu"),
  Row("hopper", "mujoco/superseded/table3_hopper_1m_h200"),
)

HEAD = (
  "task",
  "paper: PPO → TPO",
  "our PPO: train · policy",
  "our TPO: search's play",
  "our TPO: policy",
  "steps per seed (paper: 4M)",
  "S = K",
  "seeds",
  "ran on, defaults",
  "verdict",
)


class StatusError(ValueError):
  """A results folder the table cannot be read from; one line for the user."""


def number(x: float) -> str:
  """One decimal from 100 up, else three significant digits; a real minus sign."""
  if not math.isfinite(x):
    return "–"
  if x == 0 or abs(x) >= 100:
    text = f"{x:.1f}"
  else:
    text = f"{x:.{max(1, 2 - math.floor(math.log10(abs(x))))}f}"
  return text.replace("-", "−")


def actor_word(p: float) -> str:
  return "ahead" if p >= AHEAD else "behind" if p <= BEHIND else "level"


def meets_goal(entry: dict) -> bool:
  """The project's goal on one seed set: the policy's and the search's play's P(TPO > PPO) at
  least AHEAD, and the policy above its own PPO twin on at least GOAL_TWINS of the seeds."""
  policy, play = entry[POLICY], entry[PLAY]
  twins = policy["paired"]
  return (
    policy["p_tpo_gt_ppo"]["p"] >= AHEAD
    and play["p_tpo_gt_ppo"]["p"] >= AHEAD
    and twins["wins"] >= GOAL_TWINS * twins["n"]
  )


def verdict(pooled: dict, sets: list[dict]) -> str:
  """Each actor ahead, level or behind by its pooled P, then the goal on each seed set of at
  least GOAL_SEEDS seeds."""
  play = actor_word(pooled[PLAY]["p_tpo_gt_ppo"]["p"])
  policy = actor_word(pooled[POLICY]["p_tpo_gt_ppo"]["p"])
  text = f"both actors {play}" if play == policy else f"search's play {play}, policy {policy}"
  judged = [e for e in sets if e["seeds"]["tpo"] >= GOAL_SEEDS]
  if judged:
    text += f"; goal met on {sum(map(meets_goal, judged))} of {len(judged)} seed sets"
  return text


def _actor(entry: dict, metric: str) -> str:
  m = entry[metric]
  paired = m["paired"]
  p = m["p_tpo_gt_ppo"]["p"]
  return f"{number(m['tpo']['iqm'])} (P {p:.2f}, {paired['wins']}/{paired['n']})"


def _steps(total: int) -> str:
  for size, suffix in ((1_000_000, "M"), (1_000, "k")):
    if total >= size:
      return f"{total / size:.{0 if total % size == 0 or total >= 10 * size else 1}f}{suffix}"
  return str(total)


def _one(values: set, what: str, row: Row):
  if len(values) != 1:
    raise StatusError(f"{row.folder}: its {row.env} runs differ in {what} ({sorted(values)})")
  return values.pop()


def _settings(row: Row, repo: str) -> dict:
  """Steps, S, K, device and defaults of the row's runs (they must agree)."""
  entry = index_lib.load_entry(row.folder, repo)
  runs = [r for r in entry.runs if r.env == row.env]
  if not runs:
    raise StatusError(f"{row.folder}: no {row.env} run.json")
  fields = ("total_steps", "num_simulations", "num_actions")
  settings = {f: _one({r.config[f] for r in runs}, f, row) for f in fields}
  device = _one({r.device for r in runs}, "device", row)
  device = "CPU" if device.lower() == "cpu" else device.replace("NVIDIA ", "") + " GPU"
  change = index_lib.defaults_change(entry.sweep.get("superseded_by", ""))
  if change is None:
    defaults = "today's defaults"
  else:
    then = ", ".join(f"{f}={index_lib.format_value(runs[0].config[f])}" for f in change.changes)
    defaults = f"defaults before {change.date} ({then})"
  return {**settings, "ran": f"{device}, {defaults}"}


def _report(row: Row, repo: str) -> tuple[str, dict]:
  folder = os.path.join(repo, index_lib.RESULTS, row.folder, "report")
  path = os.path.join(folder, "report.json")
  if not os.path.isfile(path):
    raise StatusError(f"{os.path.relpath(path, repo)} is missing: run make report")
  tables = sorted(glob.glob(os.path.join(folder, "*.md")))
  link = os.path.relpath(tables[0] if tables else folder, repo)
  with open(path) as f:
    return link, json.load(f)


def _row_cells(row: Row, repo: str) -> list[str]:
  link, data = _report(row, repo)
  entries = [e for e in data["aggregates"]["per_env"] if e["env"] == row.env and not e["point"]]
  if not entries:
    raise StatusError(f"{link}: no {row.env} entry")
  pooled = max(entries, key=lambda e: e["seeds"]["tpo"])
  sets = [e for e in entries if e is not pooled] or [pooled]
  s = _settings(row, repo)
  paper = report_lib.PAPER_TABLE3.get(row.env)
  width = str(s["num_simulations"])
  if s["num_simulations"] != s["num_actions"]:
    width = f"S {s['num_simulations']}, K {s['num_actions']}"
  return [
    f"[{row.env}]({link})",
    f"{paper[3]:.2f} → {paper[4]:.2f}" if paper else "–",
    f"{number(pooled[PLAY]['ppo']['iqm'])} · {number(pooled[POLICY]['ppo']['iqm'])}",
    _actor(pooled, PLAY),
    _actor(pooled, POLICY),
    _steps(s["total_steps"]),
    width,
    f"{pooled['seed_set']} ({pooled['seeds']['tpo']})",
    s["ran"],
    verdict(pooled, sets),
  ]


def table(repo: str = index_lib.REPO) -> list[str]:
  """The status table's markdown lines, from the committed results."""
  rows = [(row.env, _row_cells(row, repo)) for row in ROWS]
  ran = {row.env for row in ROWS}
  for env, paper in report_lib.PAPER_TABLE3.items():
    if env not in ran:
      rows.append((env, [env, f"{paper[3]:.2f} → {paper[4]:.2f}", "not run yet"] + ["–"] * 7))
  # The proving ground, then Table 3's tasks that ran, then those not run yet, each in ROWS' or
  # Table 3's order (a stable sort).
  rows.sort(key=lambda r: (r[0] in report_lib.PAPER_TABLE3) + (r[0] not in ran))
  lines = ["| " + " | ".join(HEAD) + " |", "|" + "---|" * len(HEAD)]
  return lines + ["| " + " | ".join(cells) + " |" for _, cells in rows]


def block(repo: str = index_lib.REPO) -> str:
  """The text between the markers: the table and the rule it is judged by."""
  rule = (
    f"Figures: IQM over the seeds of each row (train · policy for PPO); P is P(TPO > PPO) over "
    f"all pairs of seeds, then the seeds whose TPO branch beat its own PPO twin. An actor is "
    f"ahead where P ≥ {AHEAD}, behind where P ≤ {BEHIND}; a seed set of {GOAL_SEEDS} meets the "
    f"goal where both P ≥ {AHEAD} and the policy wins at least {GOAL_TWINS:.0%} of its twins. "
    "The task links to its report."
  )
  return "\n".join([*table(repo), "", rule])


def _split(text: str) -> tuple[str, str, str]:
  if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
    raise StatusError(f"{README} needs one pair of status markers: {BEGIN} ... {END}")
  head, rest = text.split(BEGIN)
  body, tail = rest.split(END)
  return head, body, tail


def current(repo: str = index_lib.REPO) -> str:
  """README.md's text between the markers, as committed."""
  with open(os.path.join(repo, README)) as f:
    return _split(f.read())[1].strip("\n")


def write(repo: str = index_lib.REPO) -> bool:
  """Rewrites README.md's status table; True where it changed."""
  path = os.path.join(repo, README)
  with open(path) as f:
    text = f.read()
  head, body, tail = _split(text)
  new = f"{head}{BEGIN}\n{block(repo)}\n{END}{tail}"
  if new != text:
    with open(path, "w") as f:
      f.write(new)
  return new != text


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m tpo_jax.status", description=__doc__.split("\n")[0])
  p.add_argument("--check", action="store_true", help="exit 1 where README.md's table is stale")
  args = p.parse_args(argv)
  try:
    if args.check:
      if current() != block():
        print(f"{README}'s status table is not current: run make report", file=sys.stderr)
        return 1
      return 0
    print(f"{README}: status table {'rewritten' if write() else 'already current'}")
  except StatusError as e:
    print(f"status: {e}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
