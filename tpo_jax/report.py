"""A sweep's figures and tables, from its saved results alone: nothing is rerun.

    python -m tpo_jax.sweep report experiments/results/mujoco/table3      (make report: every sweep)

Reads every `run.json` under the results folder (with the run's metrics.jsonl and
final_metrics.json beside it) and writes into `<results>/report/`:

  curves.png             Figure 2's layout: average return of the last 100 training episodes
                         (`train/return`) against env steps, mean ± std over seeds, PPO vs TPO,
                         the switch point ρ·N as a vertical line; one panel per env. A sweep with
                         axes gets one `curves_<point>.png` per grid point.
  ablation.png           Figures 3-5's layout (sweeps with axes): one panel per env, one TPO line
                         per grid point, PPO (pair mode) as a grey reference.
  table3.md              Table 3's layout (min, avg, max over seeds of the final return, PPO, TPO
                         and Δ) beside the paper's numbers, then aggregate statistics: IQM with
                         stratified-bootstrap 95% CIs and the probability of improvement. Named
                         so only for Table 3 itself (pair mode, no axes); an ablation's or a
                         single-algorithm sweep's is `final_returns.md`.
  report.json            the same numbers, for scripts.

A run still in progress shows in the curves; only finished runs count in the tables. The
estimators (IQM, bootstrap CIs, probability of improvement) are `tpo_jax/stats.py`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import warnings

import numpy as np

from tpo_jax import config as config_lib
from tpo_jax import run_dir as run_dir_lib
from tpo_jax.stats import (
  BOOTSTRAP_REPS,
  bootstrap_ci,
  pooled_iqm,
  pooled_mean,
  probability_of_improvement,
)

RETURN_KEY = "train/return"
# The deterministic policy (its mean action) on the evaluation episodes, the same key for both
# branches: the policy's own return, where TPO's train/return is played by the search.
EVAL_KEY = "eval/return"
# The same policy's return averaged over the branch's last LATE_EVALS evaluations, all after the
# switch: a deterministic policy's return moves by tens between evaluations a few iterations
# apart (the swing-up: docs/fidelity.md), in both branches, and one final snapshot of it decides
# a seed's comparison. Reported where the runs evaluated often enough (num_evals).
LATE_KEY = "eval/return_late"
LATE_EVALS = 3
# The moving average of the policy's parameters (`policy_average`), final evaluation: the policy
# a user deploys from a run that kept one, steadier than one snapshot of the trained parameters.
AVG_KEY = "eval_avg/return"
METRICS = (RETURN_KEY, EVAL_KEY, LATE_KEY, AVG_KEY)
ALGOS = ("ppo", "tpo")
# Axis names as the paper writes them, for legends.
SYMBOLS = {"switch_ratio": "ρ", "num_actions": "K", "num_simulations": "S"}

# Table 3 of the paper (Gym v2, 4M steps, 5 seeds), as printed:
# env: (min PPO, min TPO, min Δ, avg PPO, avg TPO, avg Δ, max PPO, max TPO, max Δ).
PAPER_TABLE3 = {
  "ant": (1722.75, 4455.57, 2732.81, 1873.85, 4777.06, 2903.21, 2022.08, 5011.08, 2989.0),
  "halfcheetah": (1658.70, 1788.77, 130.06, 2530.81, 3949.05, 1418.24, 5049.07, 6734.45, 1685.38),
  "hopper": (1744.24, 2205.47, 461.22, 1937.82, 3196.14, 1258.32, 2051.89, 3613.36, 1561.47),
  "humanoid": (4269.44, 5391.43, 1121.99, 4439.58, 5460.93, 1021.35, 4609.72, 5530.43, 920.71),
  "swimmer": (109.91, 119.48, 9.57, 113.74, 120.81, 7.07, 116.74, 122.39, 5.65),
  "walker2d": (3605.27, 3788.83, 183.56, 3942.57, 4092.21, 149.63, 4155.37, 4667.64, 512.27),
}
PAPER_NAMES = {
  "ant": "Ant-v2",
  "halfcheetah": "HalfCheetah-v2",
  "hopper": "Hopper-v2",
  "humanoid": "Humanoid-v2",
  "swimmer": "Swimmer-v2",
  "walker2d": "Walker2d-v2",
}
PAPER_PPO_AVG = {env: row[3] for env, row in PAPER_TABLE3.items()}


class ReportError(ValueError):
  """Results that cannot be reported; one line for the user."""


# ------------------------------------------------------------------------------------------------
# Loading.


@dataclasses.dataclass
class Result:
  """One seed of one grid point: its curves and final returns per algorithm."""

  env: str
  label: str  # the grid point, as its folder is named
  point: dict
  seed: str
  mode: str
  config: config_lib.Config
  device: str
  curves: dict  # algo -> (env_steps [R], train/return [R])
  # metric (one of METRICS) -> algo -> its final value, finished branches only: the last
  # train/return and eval/return (final_metrics.json), the mean eval/return of the last
  # LATE_EVALS evaluations where all are after the switch, the last eval_avg/return where the
  # run kept a moving average
  finals: dict
  # The seeds trained together in this run's program (a vmapped `seeds0_1_2_3_4` folder); ()
  # for a one-seed run: every one-seed run of a grid point is one seed set.
  seed_set: tuple = ()

  def final(self, metric: str) -> dict:
    """algo -> the final value of `metric` (one of METRICS); {} where no branch has it."""
    return self.finals.get(metric, {})

  @property
  def switch_steps(self) -> int:
    return self.config.switch_iteration * self.config.horizon


def _rows(path: str) -> list[dict]:
  """metrics.jsonl rows by env_steps; a row logged twice (a resume re-ran it) keeps the last."""
  if not os.path.isfile(path):
    return []
  from tpo_jax import logger

  by_step = {row["env_steps"]: row for row in logger.read_jsonl(path)}
  return [by_step[s] for s in sorted(by_step)]


def _curve(rows: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
  steps = np.array([r["env_steps"] for r in rows], dtype=np.int64)
  values = np.array([np.nan if r.get(key) is None else r[key] for r in rows], dtype=np.float64)
  return steps, values


def _final(path: str, key: str) -> float | None:
  if not os.path.isfile(path):
    return None
  with open(path) as f:
    value = json.load(f).get(key)
  return None if value is None or not math.isfinite(value) else float(value)


def _late(rows: list[dict], key: str, after: int) -> float | None:
  """The mean of `key` over the last LATE_EVALS rows that have it, if all are past env step
  `after` (the switch) and finite; else None."""
  evals = [(r["env_steps"], r[key]) for r in rows if r.get(key) is not None]
  last = evals[-LATE_EVALS:]
  if len(last) < LATE_EVALS or last[0][0] <= after:
    return None
  values = [float(v) for _, v in last]
  return float(np.mean(values)) if all(map(math.isfinite, values)) else None


def _config(saved: dict) -> config_lib.Config:
  """The run's config; one saved before a Config change is read as it is, unvalidated."""
  try:
    return config_lib.from_dict(saved)
  except config_lib.ConfigError:
    return config_lib.from_dict(saved, check=False)


def load_results(results_dir: str) -> list[Result]:
  """Every seed of every run recorded under `results_dir`."""
  if not os.path.isdir(results_dir):
    raise ReportError(f"results folder {results_dir} does not exist")
  results = []
  for root, dirs, files in os.walk(results_dir):
    dirs[:] = sorted(d for d in dirs if d not in ("report", "checkpoints", "tb"))
    if "run.json" not in files:
      continue
    with open(os.path.join(root, "run.json")) as f:
      record = json.load(f)
    config = _config(record["config"])
    mode = record["mode"]
    switch = config.switch_iteration * config.horizon
    if mode == "pair":
      ppo_rows = _rows(os.path.join(root, "ppo", "metrics.jsonl"))
      tpo_rows = [r for r in ppo_rows if r["env_steps"] <= switch]
      tpo_rows += _rows(os.path.join(root, "tpo", "metrics.jsonl"))
      sources = {
        "ppo": (ppo_rows, os.path.join(root, "ppo")),
        "tpo": (tpo_rows, os.path.join(root, "tpo")),
      }
    else:
      sources = {mode: (_rows(os.path.join(root, "metrics.jsonl")), root)}
    seeds = record["seeds"]
    # A vmapped run has per-seed curves only if train.py logged `train/return/seed<i>`.
    per_seed = len(seeds) > 1 and any(
      f"{RETURN_KEY}/seed0" in r for rows, _ in sources.values() for r in rows
    )
    if len(seeds) == 1 or per_seed:
      keys = [
        (str(s), RETURN_KEY if len(seeds) == 1 else f"{RETURN_KEY}/seed{i}")
        for i, s in enumerate(seeds)
      ]
    else:
      keys = [(f"{seeds[0]}-{seeds[-1]} (mean of {len(seeds)})", RETURN_KEY)]
    done = [  # finished branches only (`run_dir.branch_done`)
      (a, d) for a, (_, d) in sources.items() if run_dir_lib.branch_done(d, config.num_iterations)
    ]
    for seed, key in keys:
      curves = {a: _curve(rows, key) for a, (rows, _) in sources.items() if rows}
      suffix = key[len(RETURN_KEY) :]  # "" or /seed<i>
      saved = {a: os.path.join(d, run_dir_lib.FINAL) for a, d in done}
      values = {
        m: {a: _final(f, m + suffix) for a, f in saved.items()}
        for m in (RETURN_KEY, EVAL_KEY, AVG_KEY)
      }
      values[LATE_KEY] = {a: _late(sources[a][0], EVAL_KEY + suffix, switch) for a in saved}
      results.append(
        Result(
          env=record["env"],
          label=os.path.basename(os.path.dirname(root)),
          point=record["point"],
          seed=seed,
          mode=mode,
          config=config,
          device=record.get("device", "?"),
          curves=curves,
          finals={
            m: {a: v for a, v in by_algo.items() if v is not None} for m, by_algo in values.items()
          },
          seed_set=tuple(seeds) if len(seeds) > 1 else (),
        )
      )
  if not results:
    raise ReportError(f"no runs under {results_dir} (no run.json found)")
  return results


def _sweep_info(results_dir: str) -> dict:
  """The spec the sweep saved (name, envs, ...); {} for results copied without it."""
  path = os.path.join(results_dir, "sweep.json")
  if not os.path.isfile(path):
    return {}
  with open(path) as f:
    return json.load(f)


def _env_order(results_dir: str, results: list[Result]) -> list[str]:
  order = _sweep_info(results_dir).get("envs", [])
  seen = {r.env for r in results}
  return [e for e in order if e in seen] + sorted(seen - set(order))


def _sort_points(results_dir: str, results: list[Result]) -> None:
  """Grid points in the spec's axis-value order (else by value): 4, 8, 32, not 32, 4, 8."""
  axes = _sweep_info(results_dir).get("axes", {})

  def key(r: Result):
    out = []
    for k, v in r.point.items():
      values = list(axes.get(k, []))
      number = isinstance(v, int | float) and not isinstance(v, bool)
      out.append(
        (values.index(v) if v in values else len(values), (0, v, "") if number else (1, 0, str(v)))
      )
    return tuple(out)

  results.sort(key=key)


def _labels(results: list[Result]) -> list[str]:
  return list(dict.fromkeys(r.label for r in results))


# ------------------------------------------------------------------------------------------------
# Figures.


def _mean_std(curves: list[tuple[np.ndarray, np.ndarray]]):
  """Mean and std over seeds at the env steps every seed has logged."""
  common = functools.reduce(np.intersect1d, [s for s, _ in curves])
  ys = np.stack([v[np.isin(s, common)] for s, v in curves])
  with warnings.catch_warnings():  # columns before any episode ended are all NaN
    warnings.simplefilter("ignore", RuntimeWarning)
    return common, np.nanmean(ys, axis=0), np.nanstd(ys, axis=0)


def _pretty(point: dict) -> str:
  return ", ".join(f"{SYMBOLS.get(k, k)}={v}" for k, v in point.items()) or "base"


def _settings(configs: list[config_lib.Config]) -> dict[str, str]:
  """One env's settings as the footer names them; a setting its runs disagree on is 'varied'."""

  def one(field, show):
    # The search's settings live in Config.search (flat in config.json and on the CLI).
    values = {getattr(c.search if hasattr(c.search, field) else c, field) for c in configs}
    return show(values.pop()) if len(values) == 1 else "varied"

  batch = {(c.num_envs, c.unroll_length) for c in configs}
  return {
    "preset": "preset " + one("preset", str),
    "batch": "batch {} envs x {} steps".format(*batch.pop()) if len(batch) == 1 else "batch varied",
    "K": "K=" + one("num_actions", str),
    "S": "S=" + one("num_simulations", str),
    "ρ": "ρ=" + one("switch_ratio", str),
    "steps": one("total_steps", lambda v: f"{v:,}") + " steps per seed",
  }


def _footer(results: list[Result], envs: list[str] | None = None) -> str:
  """The device, the batch and the solver settings, as every figure should name them.

  A setting every env shares is named once; one the envs differ in (the batch layout: `ENV_DIFFS`
  gives mountaincar 32 envs x 64 steps, pendulum 128 x 16) is named per env."""
  envs = [
    e for e in envs or dict.fromkeys(r.env for r in results) if any(r.env == e for r in results)
  ]
  per_env = {e: _settings([r.config for r in results if r.env == e]) for e in envs}
  shared, own = [], []
  for name in ("preset", "batch", "K", "S", "ρ", "steps"):
    values = {e: v[name] for e, v in per_env.items()}
    if len(set(values.values())) == 1:
      shared.append(next(iter(values.values())))
    else:
      own.append(name)
  parts = [f"device: {', '.join(sorted({r.device for r in results}))}", *shared]
  if own:
    parts.append(
      "per env: " + "; ".join(f"{e} " + " ".join(per_env[e][n] for n in own) for e in envs)
    )
  return " | ".join(parts)


def _panels(num: int):
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  cols = min(3, num)
  rows = math.ceil(num / cols)
  fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows + 0.6), squeeze=False)
  for ax in axes.flat[num:]:
    ax.axis("off")
  return plt, fig, list(axes.flat[:num])


def _band(ax, curves, color, label, **line):
  steps, mean, std = _mean_std(curves)
  ax.plot(steps, mean, color=color, label=f"{label} (n={len(curves)})", **line)
  ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, linewidth=0)


def _finish(plt, fig, axes, title, footer, path):
  import textwrap

  for ax in axes:
    ax.set_xlabel("env steps")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
  for ax in axes[:: min(3, len(axes))]:  # the first column
    ax.set_ylabel("average return (last 100 episodes)")
  fig.suptitle(title)
  footer = textwrap.fill(footer, int(fig.get_figwidth() * 15))
  fig.text(0.5, 0.005, footer, ha="center", va="bottom", fontsize=7, color="0.35")
  fig.tight_layout(rect=(0, 0.025 * (1 + footer.count("\n")) / fig.get_figheight() * 4, 1, 1))
  fig.savefig(path, dpi=120)
  plt.close(fig)


def plot_curves(results: list[Result], envs: list[str], title: str, path: str) -> None:
  """PPO vs TPO per env, mean ± std over seeds, the switch point as a vertical line."""
  plt, fig, axes = _panels(len(envs))
  for ax, env in zip(axes, envs, strict=True):
    runs = [r for r in results if r.env == env]
    for algo, color in (("ppo", "tab:blue"), ("tpo", "tab:red")):
      curves = [r.curves[algo] for r in runs if algo in r.curves]
      if curves:
        _band(ax, curves, color, algo.upper())
    if runs and runs[0].mode != "ppo":
      ax.axvline(
        runs[0].switch_steps,
        color="0.3",
        linestyle="--",
        linewidth=1,
        label=f"switch ρ={runs[0].config.switch_ratio:g}",
      )
    ax.set_title(env)
  _finish(plt, fig, axes, title, _footer(results, envs), path)


def plot_ablation(results: list[Result], envs: list[str], title: str, path: str) -> None:
  """Figures 3-5: one panel per env, one TPO line per grid point (mean ± std over seeds)."""
  import matplotlib

  plt, fig, axes = _panels(len(envs))
  colors = matplotlib.colormaps["tab10"].colors
  labels = _labels(results)
  for i, (ax, env) in enumerate(zip(axes, envs, strict=True)):
    runs = [r for r in results if r.env == env]
    ppo = [r.curves["ppo"] for r in runs if r.label == labels[0] and "ppo" in r.curves]
    if ppo:
      _band(ax, ppo, "0.5", "PPO", linestyle="--")
    switches = {r.switch_steps for r in runs}
    for j, label in enumerate(labels):
      group = [r for r in runs if r.label == label and "tpo" in r.curves]
      if not group:
        continue
      color = colors[j % len(colors)]
      _band(ax, [r.curves["tpo"] for r in group], color, f"TPO {_pretty(group[0].point)}")
      if len(switches) > 1:
        ax.axvline(group[0].switch_steps, color=color, linestyle=":", linewidth=1)
    if len(switches) == 1:
      ax.axvline(switches.pop(), color="0.3", linestyle="--", linewidth=1, label="switch")
    ax.set_title(f"({chr(ord('a') + i)}) {env}")
  _finish(plt, fig, axes, title, _footer(results, envs), path)


# ------------------------------------------------------------------------------------------------
# Tables.


def _fmt(x: float | None, signed: bool = False, decimals: int = 2) -> str:
  if x is None or not math.isfinite(x):
    return "–"
  return f"{x:+.{decimals}f}" if signed else f"{x:.{decimals}f}"


def _decimals(values) -> int:
  """Two decimals, or enough for two significant digits of the largest value: mountaincar's
  returns are a few hundredths, where -0.00 against -0.01 would hide the comparison."""
  finite = [abs(v) for v in np.ravel(np.asarray(values, dtype=float)) if math.isfinite(v) and v]
  return 2 if not finite else min(6, max(2, 1 - math.floor(math.log10(max(finite)))))


def _finals(group: list[Result], algo: str, metric: str = RETURN_KEY) -> np.ndarray:
  return np.array([r.final(metric)[algo] for r in group if algo in r.final(metric)])


def _span(seeds) -> str:
  """0-4 for a run of consecutive seeds, else 0,3,7."""
  try:
    values = sorted({int(s) for s in seeds})
  except ValueError:
    return ",".join(map(str, seeds))
  if len(values) > 1 and values == list(range(values[0], values[-1] + 1)):
    return f"{values[0]}-{values[-1]}"
  return ",".join(map(str, values))


def _seed_sets(group: list[Result]) -> list[tuple[str, list[Result]]]:
  """(label, results): one per seed set (a vmapped run's folder, `seeds0_1_2_3_4`, or all one-seed
  runs together), by first seed; then, with several, all of them together ("0-4 + 1000-1004")."""
  sets: dict[tuple, list[Result]] = {}
  for r in group:
    sets.setdefault(r.seed_set, []).append(r)

  def first(item):
    seeds = item[0] or tuple(r.seed for r in item[1])
    try:
      return (0, min(int(s) for s in seeds))
    except ValueError:
      return (1, 0)

  out = [(_span(k or [r.seed for r in v]), v) for k, v in sorted(sets.items(), key=first)]
  if len(out) > 1:
    out.append((" + ".join(label for label, _ in out), group))
  return out


def _paired(group: list[Result], metric: str) -> dict:
  """Each seed's TPO branch against its own PPO twin (pair mode: the TPO branch starts from that
  seed's PPO checkpoint): wins (TPO above), ties and pairs."""
  pairs = [
    (r.final(metric)["tpo"], r.final(metric)["ppo"])
    for r in group
    if r.mode == "pair" and all(a in r.final(metric) for a in ALGOS)
  ]
  return {
    "wins": sum(t > p for t, p in pairs),
    "ties": sum(t == p for t, p in pairs),
    "n": len(pairs),
  }


def _fmt_paired(paired: dict) -> str:
  if not paired["n"]:
    return "–"
  ties = paired["ties"]
  return f"{paired['wins']}/{paired['n']}" + (
    f" ({ties} tie{'s' if ties > 1 else ''})" if ties else ""
  )


def _counts(group: list[Result], algos: list[str]) -> tuple[dict, str]:
  counts = {a: len(_finals(group, a)) for a in algos}
  text = (
    "/".join(str(counts[a]) for a in algos)
    if len(set(counts.values())) > 1
    else str(counts[algos[0]])
  )
  return counts, text


# Column names: TPO's train/return is the search's play, not the policy's (see the report's text).
TPO_TRAIN = "TPO (played by the search)"
METRIC_NAMES = {
  RETURN_KEY: "train/return (TPO: played by the search)",
  EVAL_KEY: "eval/return (policy mean, both)",
  LATE_KEY: f"eval/return, last {LATE_EVALS} evaluations (policy mean, both)",
  AVG_KEY: "eval_avg/return (averaged parameters' policy mean, both)",
}
# What a metric's P and twin columns are prefixed with.
SHORT = {
  RETURN_KEY: "train",
  EVAL_KEY: "eval",
  LATE_KEY: f"eval, last {LATE_EVALS}",
  AVG_KEY: "eval_avg",
}


def table3(results: list[Result], envs: list[str]) -> tuple[list[str], list[dict]]:
  """Markdown lines and rows: min, avg and max over seeds of the final train/return, per algorithm,
  one row per seed set (and all sets together when there are several)."""
  algos = [a for a in ALGOS if any(a in r.final(RETURN_KEY) or a in r.curves for r in results)]
  both = len(algos) == 2
  labels = _labels(results)
  head = ["Env", "Run"] if len(labels) > 1 else ["Env", "Source"]
  head += ["Seed set", "Seeds"]
  names = {"ppo": "PPO", "tpo": "TPO (search)"}
  for stat in ("Min", "Avg", "Max"):
    head += [f"{stat} {names[a]}" for a in algos] + ([f"{stat} Δ"] if both else [])
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  rows = []
  for env in envs:
    for label in labels:
      group = [r for r in results if r.env == env and r.label == label]
      if not group:
        continue
      places = _decimals([_finals(group, a) for a in algos if len(_finals(group, a))] or [0])
      for seed_set, members in _seed_sets(group):
        finals = {a: _finals(members, a) for a in algos}
        counts, count_text = _counts(members, algos)
        cells = [env, "ours" if len(labels) == 1 else _pretty(group[0].point), seed_set, count_text]
        row = {"env": env, "point": group[0].point, "seed_set": seed_set, "seeds": counts}
        for stat, fn in (("min", np.min), ("avg", np.mean), ("max", np.max)):
          values = {a: float(fn(v)) if len(v) else None for a, v in finals.items()}
          cells += [_fmt(values[a], decimals=places) for a in algos]
          row.update({f"{stat}_{a}": values[a] for a in algos})
          if both:
            delta = None if None in values.values() else values["tpo"] - values["ppo"]
            cells.append(_fmt(delta, signed=True, decimals=places))
            row[f"{stat}_delta"] = delta
        lines.append("| " + " | ".join(cells) + " |")
        rows.append(row)
    if env in PAPER_TABLE3:
      paper = PAPER_TABLE3[env]
      cells = [env, f"paper ({PAPER_NAMES[env]})", "–", "5"]
      for s in range(3):
        mn = dict(zip(("ppo", "tpo", "delta"), paper[3 * s : 3 * s + 3], strict=True))
        cells += [_fmt(mn[a]) for a in algos] + ([_fmt(mn["delta"], signed=True)] if both else [])
      lines.append("| " + " | ".join(cells) + " |")
  return lines, rows


def _ci(
  values: list[np.ndarray], statistic, decimals: int = 2, name: str = "value"
) -> tuple[str, dict | None]:
  """'point [low, high]' and its numbers ({name: point, "low", "high"}); '–' and None when a
  group is empty."""
  if not values or min(map(len, values)) == 0:
    return "–", None
  point, low, high = bootstrap_ci(values, statistic)
  text = "{:.{d}f} [{:.{d}f}, {:.{d}f}]".format(point, low, high, d=decimals)
  return text, {name: point, "low": low, "high": high}


def _metrics(results: list[Result]) -> list[str]:
  """The metrics some run has a final value of (eval/return only where an evaluation ran)."""
  return [m for m in METRICS if any(r.final(m) for r in results)]


# Per-env column names: TPO's train/return is the search's play, its eval/return the policy's.
COLUMNS = {
  (RETURN_KEY, "ppo"): "train/return PPO IQM [95% CI]",
  (RETURN_KEY, "tpo"): f"train/return {TPO_TRAIN} IQM [95% CI]",
  (EVAL_KEY, "ppo"): "eval/return PPO IQM [95% CI] (policy mean)",
  (EVAL_KEY, "tpo"): "eval/return TPO IQM [95% CI] (policy mean)",
  (LATE_KEY, "ppo"): f"eval/return, last {LATE_EVALS} evaluations, PPO IQM [95% CI]",
  (LATE_KEY, "tpo"): f"eval/return, last {LATE_EVALS} evaluations, TPO IQM [95% CI]",
  (AVG_KEY, "ppo"): "eval_avg/return PPO IQM [95% CI] (averaged parameters)",
  (AVG_KEY, "tpo"): "eval_avg/return TPO IQM [95% CI] (averaged parameters)",
}


def _compare(
  scores: dict, paired: dict, algos: list[str], statistics, decimals: int = 2
) -> tuple[list[str], dict]:
  """Cells and numbers of one metric: `statistics` of each algo's scores (algo -> [per-env
  arrays]), then with both algos P(TPO > PPO) and the paired win rate."""
  cells, numbers = [], {}
  for a in algos:
    for i, statistic in enumerate(statistics):
      text, value = _ci(scores[a], statistic, decimals, "iqm")
      cells.append(text)
      if i == 0 and value is not None:
        numbers[a] = value
  if len(algos) == 2:
    text, p = _ci(scores["tpo"] + scores["ppo"], probability_of_improvement, name="p")
    cells += [text, _fmt_paired(paired)]
    numbers.update({"paired": paired, **({"p_tpo_gt_ppo": p} if p is not None else {})})
  return cells, numbers


def _per_env(results, envs, algos, metrics) -> tuple[list[str], list[dict]]:
  labels = _labels(results)
  one = len(labels) == 1  # no Run column for a sweep without axes
  head = ["Env"] + ([] if one else ["Run"]) + ["Seed set", "Seeds"]
  for m in metrics:
    head += [COLUMNS[m, a] for a in algos]
    short = SHORT[m]
    head += [f"{short}: P(TPO > PPO) [95% CI]", f"{short}: TPO > own PPO twin"] * (len(algos) == 2)
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  entries = []
  for env in envs:
    for label in labels:
      group = [r for r in results if r.env == env and r.label == label]
      places = {m: _decimals([_finals(group, a, m) for a in algos] or [0]) for m in metrics}
      for seed_set, members in _seed_sets(group) if group else []:
        counts, count_text = _counts(members, algos)
        cells = [env] + ([] if one else [_pretty(group[0].point)]) + [seed_set, count_text]
        entry = {"env": env, "point": group[0].point, "seed_set": seed_set, "seeds": counts}
        for m in metrics:
          scores = {a: [_finals(members, a, m)] for a in algos}
          paired = _paired(members, m)
          metric_cells, entry[m] = _compare(scores, paired, algos, [pooled_iqm], places[m])
          cells += metric_cells
        lines.append("| " + " | ".join(cells) + " |")
        entries.append(entry)
  return lines, entries


def _references(results, envs, metrics) -> dict:
  """metric -> env -> (scale, source): the paper's PPO average, else our PPO mean of that metric."""
  references: dict = {m: {} for m in metrics}
  for m in metrics:
    for env in envs:
      ours = _finals([r for r in results if r.env == env], "ppo", m)
      if env in PAPER_PPO_AVG:
        references[m][env] = (PAPER_PPO_AVG[env], "paper PPO avg")
      elif len(ours) and abs(ours.mean()) > 0:
        references[m][env] = (abs(float(ours.mean())), "our PPO mean")
  return references


def _pooled_sets(results: list[Result], label: str, pooled: list[str]) -> list[tuple[str, dict]]:
  """(seed set, env -> results): the seed sets every env has, then all seeds where none of those
  is all of them."""
  by_env = {
    e: dict(_seed_sets([r for r in results if r.label == label and r.env == e])) for e in pooled
  }
  if not all(by_env.values()):
    return []
  common = [s for s in by_env[pooled[0]] if all(s in by_env[e] for e in pooled)]
  rows = [(s, {e: by_env[e][s] for e in pooled}) for s in common]
  every = {e: [r for r in results if r.label == label and r.env == e] for e in pooled}
  if not any(all(len(m[e]) == len(every[e]) for e in pooled) for _, m in rows):
    rows.append(("all seeds", every))
  return rows


def _across_envs(results, envs, algos, metrics) -> tuple[list[str], list[dict]]:
  """Scores normalised per env by a reference (`_references`), so that one IQM pools envs of
  very different scales."""
  references = _references(results, envs, metrics)
  pooled = [e for e in envs if all(e in references[m] for m in metrics)]
  if len(pooled) < 2:
    return [], []
  labels = _labels(results)
  one = len(labels) == 1
  refs = "; ".join(
    f"{m}: " + ", ".join(f"{e} {references[m][e][1]} {references[m][e][0]:.3g}" for e in pooled)
    for m in metrics
  )
  lines = [
    "",
    f"Across envs ({', '.join(pooled)}): final returns divided by each env's reference of the "
    f"same metric ({refs}), pooled; CIs resample seeds within each env. The paired win rate "
    "counts every env's seeds.",
    "",
  ]
  head = ([] if one else ["Run"]) + ["Seed set", "Metric"]
  head += [f"{a.upper()} {s} [95% CI]" for a in algos for s in ("IQM", "mean")]
  head += ["P(TPO > PPO) [95% CI]", "TPO > own PPO twin"] * (len(algos) == 2)
  lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  entries = []
  for label in labels:
    point = next(r.point for r in results if r.label == label)
    for seed_set, members in _pooled_sets(results, label, pooled):
      for m in metrics:
        scores = {
          a: [_finals(members[e], a, m) / references[m][e][0] for e in pooled] for a in algos
        }
        paired = [_paired(members[e], m) for e in pooled]
        paired = {k: sum(x[k] for x in paired) for k in ("wins", "ties", "n")}
        cells, numbers = _compare(scores, paired, algos, [pooled_iqm, pooled_mean])
        cells = ([] if one else [_pretty(point)]) + [seed_set, METRIC_NAMES[m]] + cells
        lines.append("| " + " | ".join(cells) + " |")
        entries.append({"point": point, "seed_set": seed_set, "metric": m, **numbers})
  return lines, entries


def aggregates(results: list[Result], envs: list[str]) -> tuple[list[str], dict]:
  """Per env and seed set, for train/return and eval/return: IQM with stratified-bootstrap 95%
  CIs; where both ran, P(TPO > PPO) over all pairs of seeds and the paired win rate (each seed's
  TPO branch against its own PPO twin). Then the same across envs, normalised."""
  algos = [a for a in ALGOS if any(a in r.final(RETURN_KEY) for r in results)]
  metrics = _metrics(results)
  lines, per_env = _per_env(results, envs, algos, metrics)
  across_lines, across = _across_envs(results, envs, algos, metrics)
  return lines + across_lines, {"per_env": per_env, "across_envs": across}


# ------------------------------------------------------------------------------------------------
# The report.


def table_name(results: list[Result]) -> str:
  """`table3.md` for Table 3 itself (PPO vs TPO, pair mode, no axes), else `final_returns.md`."""
  is_table3 = len(_labels(results)) == 1 and all(r.mode == "pair" for r in results)
  return "table3.md" if is_table3 else "final_returns.md"


def write_report(results_dir: str) -> list[str]:
  """Writes every figure and table of a sweep into <results_dir>/report/; returns the paths."""
  results = load_results(results_dir)
  envs = _env_order(results_dir, results)
  _sort_points(results_dir, results)
  labels = _labels(results)
  name = _sweep_info(results_dir).get("name") or os.path.basename(os.path.normpath(results_dir))
  out = os.path.join(results_dir, "report")
  os.makedirs(out, exist_ok=True)
  paths = []
  for label in labels:
    group = [r for r in results if r.label == label]
    if len(labels) == 1 or group[0].mode == "pair":
      path = os.path.join(out, "curves.png" if len(labels) == 1 else f"curves_{label}.png")
      title = f"{name}: PPO vs TPO" + ("" if len(labels) == 1 else f", {_pretty(group[0].point)}")
      plot_curves(group, [e for e in envs if any(r.env == e for r in group)], title, path)
      paths.append(path)
  if len(labels) > 1:
    path = os.path.join(out, "ablation.png")
    axes = ", ".join(SYMBOLS.get(k, k) for k in results[0].point)
    plot_ablation(results, envs, f"{name}: TPO training curves, varying {axes}", path)
    paths.append(path)

  table_lines, table_rows = table3(results, envs)
  agg_lines, agg = aggregates(results, envs)
  both = all(any(a in r.final(RETURN_KEY) for r in results) for a in ALGOS)
  has_tpo = any("tpo" in r.final(RETURN_KEY) for r in results)
  has_eval = EVAL_KEY in _metrics(results)
  has_late = LATE_KEY in _metrics(results)
  has_avg = AVG_KEY in _metrics(results)
  doc = [
    f"# {name}: final return (Table 3 layout)",
    "",
    f"Final `{RETURN_KEY}` (mean return of the last 100 training episodes, the paper's metric) of "
    "each seed; min, avg and max over the finished seeds"
    + ("; Δ = TPO − PPO of each column" if both else "")
    + "; one row per seed set (the seeds trained together in one vmapped run), and all sets "
    "together where there are several. Paper rows: Table 3 (Gym v2, 4M steps, ρ = 0.5, "
    "K = S = 32, 5 seeds), copied for comparison; the MuJoCo envs here are MJX ports.",
    "",
    *(
      [
        "TPO's `train/return` is played by the tree search, which steps the true simulator "
        "many times per real step; PPO's by its sampling policy. The policy each branch ends "
        f"with is compared by `{EVAL_KEY}` below: the deterministic policy (its mean action) on "
        "the same evaluation episodes in both branches.",
        "",
      ]
      if has_tpo
      else []
    ),
    f"Settings: {_footer(results, envs)}.",
    "",
    *table_lines,
    "",
    "## Aggregate statistics",
    "",
    "IQM: the mean of the middle 50% of seeds' final returns (Agarwal et al., 2021). 95% "
    f"CIs: percentile stratified bootstrap, {BOOTSTRAP_REPS} resamples of the seeds."
    + (
      f" `{RETURN_KEY}`: as above (TPO's played by the search)."
      + (f" `{EVAL_KEY}`: the final evaluation of the deterministic policy." if has_eval else "")
      + (
        f" `{EVAL_KEY}`, last {LATE_EVALS} evaluations: the same policy's return averaged over"
        f" the branch's last {LATE_EVALS} evaluations (all after the switch), which moves less"
        " between neighbouring iterations than one snapshot does."
        if has_late
        else ""
      )
      + (
        f" `{AVG_KEY}`: the final evaluation of the deterministic policy of the parameters'"
        " moving average (`policy_average`), on the same episodes; training never reads it."
        if has_avg
        else ""
      )
      if has_tpo
      else ""
    )
    + (
      " P(TPO > PPO): the chance that a TPO seed beats a PPO seed, over all pairs (ties count "
      "half). TPO > own PPO twin: the seeds whose TPO branch ends above its own PPO branch "
      "(the same seed; the TPO branch starts from that seed's PPO checkpoint), of the pairs."
      if both
      else ""
    ),
    "",
    *agg_lines,
    "",
  ]
  path = os.path.join(out, table_name(results))
  with open(path, "w") as f:
    f.write("\n".join(doc))
  paths.append(path)
  with open(os.path.join(out, "report.json"), "w") as f:
    json.dump({"table3": table_rows, "aggregates": agg}, f, indent=2)
  paths.append(os.path.join(out, "report.json"))
  print(f"report: {', '.join(os.path.relpath(p) for p in paths)}")
  return paths
