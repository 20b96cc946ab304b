"""`python -m tpo_jax.sweep`: grids of training runs from a JSON spec, resumable, and their report.

    python -m tpo_jax.sweep run experiments/fig4_num_actions.json --dry-run
    python -m tpo_jax.sweep run experiments/table3.json --small --envs point --seeds 0,1
    python -m tpo_jax.sweep report experiments/results/mujoco/table3

A spec (`experiments/*.json`) is a grid: envs x axis values x seeds. Every grid point is one run
of `train.py` in mode pair (PPO to the full budget, TPO branched from its checkpoint at ρ·N), tpo
(Algorithm 1 in one program) or ppo:

    {"name": "fig4_num_actions", "envs": ["hopper", "ant", "humanoid"], "seeds": 5,
     "preset": "paper", "mode": "tpo", "overrides": {"switch_ratio": 0.5},
     "axes": {"num_actions": [4, 8, 32]}}

Layout: `<out>/<env>/<point>/seed<k>/` holds one run (train.py's config.json, metrics.jsonl,
final_metrics.json and checkpoints/; in pair mode under ppo/ and tpo/) and `run.json`, the
sweep's record of what it is. Each seed is its own run, so the report has per-seed curves;
`"vmap_seeds": true` trains all seeds of a point in one program instead (`num_seeds`).

Everything, every grid point through `config.make`, is validated before the first run starts.
Restarted, a sweep skips finished runs (`run_dir.status`: final metrics of the last iteration, in
both branches of a pair) and resumes the others from their latest checkpoint; a run's folder has
one owner at a time (a second sweep over it fails that run in one line). See docs/sweeps.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import shutil
import sys
import time
from typing import Any

import jax

from tpo_jax import checkpoint as checkpoint_lib
from tpo_jax import cli
from tpo_jax import config as config_lib
from tpo_jax import envs as envs_lib
from tpo_jax import report as report_lib
from tpo_jax import results_index as index_lib
from tpo_jax import run_dir as run_dir_lib
from tpo_jax import train as train_lib
from tpo_jax.search_config import SearchConfig

SPEC_KEYS = (
  "name",
  "description",
  "envs",
  "seeds",
  "preset",
  "mode",
  "overrides",
  "axes",
  "vmap_seeds",
  "out",
)
# Fields the sweep itself sets, or that only the spec's own keys may set.
_RESERVED = {
  "env": "envs",
  "seed": "seeds",
  "num_seeds": "vmap_seeds",
  "preset": "preset",
  "run_dir": "--out",
}
# Fields that only act in the TPO phase: an axis over one of them in mode ppo does nothing. The
# search's come from SearchConfig (discount acts in PPO too).
TPO_FIELDS = (
  "switch_ratio",
  "sigma_coef",
  "log_sigma_loss",
  "replay_iterations",
  "tpo_num_epochs",
  "tpo_learning_rate",
) + tuple(name for name in SearchConfig.field_names() if name != "discount")

# Wall-clock of one batched MJX env step on one H100, in ms, for --dry-run's estimate, by task
# and by (task, (solver iterations, ls_iterations)) where measured. MJX's batched step is
# launch-bound up to thousands of envs, so a search step of B x K states costs about what a
# rollout step of B does (see config.PRESETS). Measured (BENCHMARKS.md, 2026-12-15): hopper 10.2
# ms at 128 envs and 13.7 ms at 2048 with its XML's solver (4 / 50), 1.04 / 1.23 ms at 1 / 4;
# ant (already 1 / 4 in brax's MJX ant) 57 ms. The others are guesses. point is pure JAX: ~0.
MS_PER_BATCHED_STEP = {
  "ant": 57.0,
  "humanoid": 110.0,
  "halfcheetah": 60.0,
  "hopper": 14.0,
  "swimmer": 60.0,
  "walker2d": 60.0,
  # Guesses, not measured on a GPU: tiny models (3-4 dofs) at solver 2 / 5 (ENV_DIFFS), between
  # hopper's 1 / 4 and 4 / 10. On the 2-core CPU: 1.6 / 1.9 ms at 128 envs (docs/fidelity.md).
  "inverted_double_pendulum": 2.0,
  "reacher": 2.0,
  "point": 0.1,
  "pendulum": 0.1,
  "mountaincar": 0.1,
}
MS_PER_BATCHED_STEP_SOLVER = {("hopper", (1, 4)): 1.3}


def ms_per_batched_step(config: config_lib.Config) -> float:
  """`MS_PER_BATCHED_STEP` for the config's task, at its solver setting where measured."""
  solver = (config.solver_iterations, config.solver_ls_iterations)
  default = MS_PER_BATCHED_STEP.get(config.env, 60.0)
  return MS_PER_BATCHED_STEP_SOLVER.get((config.env, solver), default)


ESTIMATE_DEVICE = "one H100"

# --small: the smoke preset's sizes override the spec's own, so any spec runs on CPU in minutes.
# Axis values and --set still apply on top.
SMALL_PRESET = "smoke"


@dataclasses.dataclass(frozen=True)
class Spec:
  name: str
  envs: tuple[str, ...]
  seeds: tuple[int, ...]
  preset: str = "paper"
  mode: str = "pair"
  overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
  axes: dict[str, tuple] = dataclasses.field(default_factory=dict)
  vmap_seeds: bool = False
  description: str = ""
  small: bool = False
  # The results folder, relative to the repository root ("": experiments/results/<name>).
  out: str = ""


@dataclasses.dataclass(frozen=True)
class Run:
  """One grid point of one env: a run directory and its effective config."""

  env: str
  seeds: tuple[int, ...]  # one, or all of them when vmapped
  point: tuple[tuple[str, Any], ...]  # ((axis, value), ...) in the spec's axis order
  mode: str
  config: config_lib.Config
  run_dir: str

  @property
  def label(self) -> str:
    return point_label(self.point)


@dataclasses.dataclass(frozen=True)
class Cost:
  """What a run costs: iterations per phase, env steps, and sequential batched env calls."""

  ppo_iterations: int
  tpo_iterations: int
  env_steps: int  # real transitions, all seeds
  search_steps: int  # states the tree search steps, all seeds
  batched_steps: int  # sequential batched env calls (vmapped seeds share them)
  seconds: float


# ------------------------------------------------------------------------------------------------
# Specs.


def _fail(message: str):
  raise config_lib.ConfigError(message)


def _format_value(value: Any) -> str:
  if isinstance(value, bool):
    return str(value).lower()
  if isinstance(value, tuple | list):
    return "x".join(str(v) for v in value)
  return str(value)


def point_label(point) -> str:
  """`num_actions=4__prior=uniform`; `base` for the spec without axes."""
  return "__".join(f"{k}={_format_value(v)}" for k, v in point) or "base"


def _seed_list(value: Any, source: str) -> tuple[int, ...]:
  """5 -> (0..4); [0, 3] -> (0, 3); "0,1" or "0-4" (CLI) -> ints."""
  if isinstance(value, str):
    seeds = []
    for part in (p for p in value.split(",") if p.strip()):
      lo, _, hi = part.partition("-")
      if not (lo.strip().isdigit() and (not hi or hi.strip().isdigit())):
        _fail(f"seeds in {source} must be integers like 0,1,2 or 0-4, got {value!r}")
      seeds += range(int(lo), int(hi or lo) + 1)
    return tuple(seeds)
  if isinstance(value, int) and not isinstance(value, bool):
    return tuple(range(value))
  if isinstance(value, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in value):
    return tuple(value)
  _fail(f"seeds in {source} must be a count or a list of integers, got {value!r}")


def parse_spec(data: Any, source: str = "spec") -> Spec:
  """A Spec from a spec's JSON object; a bad key or type is one line (ConfigError)."""
  if not isinstance(data, dict):
    _fail(f"{source} must hold a JSON object with keys {', '.join(SPEC_KEYS)}")
  unknown = [k for k in data if k not in SPEC_KEYS]
  if unknown:
    _fail(f"unknown key {unknown[0]!r} in {source}; valid keys: {', '.join(SPEC_KEYS)}")
  for key in ("name", "envs", "seeds"):
    if key not in data:
      _fail(f"{source} has no {key!r}")
  name, envs = data["name"], data["envs"]
  if not isinstance(name, str) or not name or os.sep in name:
    _fail(f"name in {source} must be a non-empty string without {os.sep!r}, got {name!r}")
  if isinstance(envs, str):
    envs = [envs]
  if not isinstance(envs, list) or not all(isinstance(e, str) for e in envs):
    _fail(f"envs in {source} must be a list of env names, got {envs!r}")
  overrides, axes = data.get("overrides", {}), data.get("axes", {})
  if not isinstance(overrides, dict):
    _fail(f"overrides in {source} must be a JSON object of field: value")
  if not isinstance(axes, dict):
    _fail(f"axes in {source} must be a JSON object of field: [values]")
  for field, values in axes.items():
    if not isinstance(values, list):
      _fail(f"axis {field!r} in {source} must be a list of values, got {values!r}")
  vmap_seeds = data.get("vmap_seeds", False)
  if not isinstance(vmap_seeds, bool):
    _fail(f"vmap_seeds in {source} must be true or false, got {vmap_seeds!r}")
  out = data.get("out", "")
  if not isinstance(out, str) or os.path.isabs(out):
    _fail(f"out in {source} must be a folder relative to the repository root, got {out!r}")
  return Spec(
    name=name,
    envs=tuple(envs),
    seeds=_seed_list(data["seeds"], source),
    preset=data.get("preset", "paper"),
    mode=data.get("mode", "pair"),
    overrides=dict(overrides),
    axes={k: tuple(v) for k, v in axes.items()},
    vmap_seeds=vmap_seeds,
    description=data.get("description", ""),
    out=out,
  )


def load_spec(path: str) -> Spec:
  return parse_spec(config_lib.load_file(path), f"spec {path}")


def default_out(spec: Spec) -> str:
  """Where a spec's results go without --out: its `out` (every spec in experiments/ names one, in
  the group of experiments/results/ it belongs to), else experiments/results/<name>; `-small`
  appended for --small."""
  out = spec.out or os.path.join("experiments", "results", spec.name)
  return out + ("-small" if spec.small else "")


def apply_cli(
  spec: Spec,
  envs: str | None = None,
  seeds: str | None = None,
  sets: list[str] = (),
  small: bool = False,
  fields: dict[str, Any] | None = None,
) -> Spec:
  """The spec with --envs, --seeds, --small, `fields` ({field: value}: the --config file's, then
  the --FIELD flags') and --set field=value, in that order. A field that is an axis takes that
  value alone; `preset`, `mode` and `vmap_seeds` set the spec's own keys."""
  changes: dict[str, Any] = {"small": small}
  if envs is not None:
    changes["envs"] = tuple(e.strip() for e in envs.split(",") if e.strip())
  if seeds is not None:
    changes["seeds"] = _seed_list(seeds, "--seeds")
  overrides, axes = dict(spec.overrides), dict(spec.axes)
  given = list((fields or {}).items())
  for item in sets:
    field, eq, value = item.partition("=")
    if not eq or not field.strip():
      _fail(f"--set takes field=value, got {item!r}")
    given.append((field.strip(), value))
  for field, value in given:
    if field in ("preset", "mode"):
      changes[field] = value
    elif field == "vmap_seeds":
      if str(value).lower() not in ("true", "false"):
        _fail(f"--set vmap_seeds takes true or false, got {value!r}")
      changes[field] = str(value).lower() == "true"
    elif field in axes:
      axes[field] = (value,)
    else:
      overrides[field] = value
  return dataclasses.replace(spec, overrides=overrides, axes=axes, **changes)


# ------------------------------------------------------------------------------------------------
# The plan: every run of the grid, validated before any starts.


def _check_grid(spec: Spec) -> None:
  if spec.mode not in train_lib.MODES:
    _fail(f"unknown mode {spec.mode!r}; valid modes: {', '.join(train_lib.MODES)}")
  if spec.preset not in config_lib.PRESETS:
    _fail(f"unknown preset {spec.preset!r}; valid presets: {', '.join(config_lib.PRESETS)}")
  for env in spec.envs:
    try:
      envs_lib.check_name(env)
    except ValueError as e:
      _fail(str(e))
  fields = list(config_lib.FIELDS)
  for kind, names in (("axis", spec.axes), ("override", spec.overrides)):
    for field in names:
      if field in _RESERVED:
        _fail(f"{field!r} cannot be an {kind}: the spec's {_RESERVED[field]!r} sets it")
      if field not in fields:
        _fail(f"unknown {kind} {field!r}: not a Config field; valid: {', '.join(fields)}")
  for field, values in spec.axes.items():
    if spec.mode == "ppo" and field in TPO_FIELDS:
      _fail(f"axis {field!r} only acts in the TPO phase, and mode is ppo")
    if len(set(map(json.dumps, values))) < len(values):
      _fail(f"axis {field!r} repeats a value: {list(values)}")
  for key, values in (("envs", spec.envs), ("seeds", spec.seeds)):
    if len(set(values)) < len(values):
      _fail(f"{key} repeats an entry: {list(values)}")
  empty = [k for k, v in (("envs", spec.envs), ("seeds", spec.seeds)) if not v]
  empty += [f"axis {k!r}" for k, v in spec.axes.items() if not v]
  if empty:
    _fail(f"empty grid: {empty[0]} has no values in spec {spec.name!r}")


def _normalised(d: dict) -> dict:
  return json.loads(json.dumps(d))


def plan(spec: Spec, out: str) -> list[Run]:
  """Every run of the grid, env-major; raises ConfigError (one line) before anything runs."""
  _check_grid(spec)
  preset = SMALL_PRESET if spec.small else spec.preset
  small = config_lib.PRESETS[SMALL_PRESET] if spec.small else {}
  seed_groups = [spec.seeds] if spec.vmap_seeds else [(s,) for s in spec.seeds]
  runs = []
  for env in spec.envs:
    for values in itertools.product(*spec.axes.values()):
      for seeds in seed_groups:
        overrides = {
          **spec.overrides,
          **small,
          **dict(zip(spec.axes, values, strict=True)),
          "seed": seeds[0],
          "num_seeds": len(seeds),
        }
        try:
          config = config_lib.make(env, preset, overrides)
        except config_lib.ConfigError as e:
          where = point_label(tuple(zip(spec.axes, values, strict=True)))
          raise config_lib.ConfigError(f"{env} {where} seed {seeds[0]}: {e}") from None
        point = tuple((k, config.get(k)) for k in spec.axes)
        seed_dir = f"seed{seeds[0]}" if len(seeds) == 1 else "seeds" + "_".join(map(str, seeds))
        run_dir = os.path.abspath(os.path.join(out, env, point_label(point), seed_dir))
        runs.append(Run(env, seeds, point, spec.mode, config, run_dir))
  for run in runs:
    _check_record(run)
  return runs


def _record_path(run: Run) -> str:
  return os.path.join(run.run_dir, "run.json")


def _check_record(run: Run) -> None:
  """A run directory is reused only for the same run: same mode and effective config."""
  if not os.path.isfile(_record_path(run)):
    return
  with open(_record_path(run)) as f:
    saved = json.load(f)
  old, new = saved.get("config", {}), _normalised(run.config.to_dict())
  # A field added to Config since the run started is the same run if it holds the default.
  defaults = _normalised(config_lib.BASE.to_dict())
  changed = [k for k in new if k != "run_dir" and old.get(k, defaults[k]) != new[k]]
  if saved.get("mode") != run.mode:
    changed.insert(0, "mode")
    old, new = {"mode": saved.get("mode")}, {"mode": run.mode}
  if changed:
    k = changed[0]
    _fail(
      f"{run.run_dir} holds a different run ({k}: {old.get(k)!r} there, {new.get(k)!r} "
      f"now); pass another --out or remove that folder"
    )


def _typed(field: str, value: Any) -> Any:
  """`value` as the Config field's type, in JSON's form: 2 for "2", true for "true", [64, 64]."""
  return _normalised({"v": config_lib.coerce(field, value)})["v"]


def sweep_record(spec: Spec, out: str) -> dict:
  """sweep.json: the spec as run (--envs, --seeds and --set applied), its overrides and axis
  values typed as their Config fields (the command line's strings coerced), `out` relative to
  where the sweep ran (the repository root, for make), and what it ran on and when: `ran`
  (date, commit), `machine` and `defaults_of` (`results_index.DEFAULTS_HISTORY`)."""
  device = jax.devices()[0]
  return _normalised(
    {
      **dataclasses.asdict(spec),
      "overrides": {k: _typed(k, v) for k, v in spec.overrides.items()},
      "axes": {k: [_typed(k, v) for v in values] for k, values in spec.axes.items()},
      "out": os.path.relpath(out),
      **index_lib.provenance(device.device_kind, jax.device_count()),
    }
  )


def _write_record(run: Run, spec_name: str) -> None:
  record = {
    "spec": spec_name,
    "env": run.env,
    "seeds": list(run.seeds),
    "point": dict(run.point),
    "mode": run.mode,
    "config": run.config.to_dict(),
    "device": jax.devices()[0].device_kind,
  }
  with open(_record_path(run), "w") as f:
    json.dump(record, f, indent=2)


# ------------------------------------------------------------------------------------------------
# Cost.


def estimate(config: config_lib.Config, mode: str) -> Cost:
  """Env steps (the search's included) and wall-clock from `MS_PER_BATCHED_STEP`.

  A TPO decision steps `SearchConfig.env_steps` states in `SearchConfig.env_calls` batched calls
  (the account bench_search.py uses too), plus the real step. SGD, compiles and the host loop are
  not counted.
  """
  n, switch = config.num_iterations, config.switch_iteration
  ppo_its, tpo_its = {"pair": (n, n - switch), "tpo": (switch, n - switch), "ppo": (n, 0)}[mode]
  search = config.search
  search_per_decision, calls_per_decision = search.env_steps(), search.env_calls
  steps_per_it = config.horizon * config.num_seeds
  evals = config.num_evals * (2 if mode == "pair" else 1)  # pair: at most, in both branches
  batched = (
    ppo_its * config.unroll_length
    + tpo_its * config.unroll_length * (1 + calls_per_decision)
    + evals * config.episode_length
  )
  ms = ms_per_batched_step(config)
  return Cost(
    ppo_iterations=ppo_its,
    tpo_iterations=tpo_its,
    env_steps=(ppo_its + tpo_its) * steps_per_it,
    search_steps=tpo_its * steps_per_it * search_per_decision,
    batched_steps=batched,
    seconds=batched * ms / 1000.0,
  )


def _si(x: float) -> str:
  for unit, size in (("T", 1e12), ("G", 1e9), ("M", 1e6), ("k", 1e3)):
    if abs(x) >= size:
      return f"{x / size:.1f}{unit}"
  return f"{x:.0f}"


_duration = train_lib.duration


# ------------------------------------------------------------------------------------------------
# Running.


def _has_checkpoint(run_dir: str) -> bool:
  return checkpoint_lib.latest_complete(os.path.join(run_dir, "checkpoints")) is not None


def run_status(run: Run) -> str:
  """'done', 'resume' (a checkpoint to go on from) or 'new' (`run_dir.status`)."""
  return run_dir_lib.status(run.run_dir, run.mode, run.config.num_iterations)


def _drop_stale_logs(run_dir: str) -> None:
  """A run killed before its first checkpoint starts again from scratch: its partial metrics go,
  or the new rows would be appended to them."""
  if _has_checkpoint(run_dir):
    return
  for name in ("metrics.jsonl", "metrics.csv", "tb"):
    path = os.path.join(run_dir, name)
    if os.path.isdir(path):
      shutil.rmtree(path)
    elif os.path.exists(path):
      os.remove(path)


def execute(run: Run, spec_name: str, progress: bool = False) -> str:
  """Runs, resumes or skips one run; returns 'skipped', 'resumed' or 'ran'."""
  status = run_status(run)
  if status == "done":
    if run.mode == "pair" and not os.path.isfile(os.path.join(run.run_dir, run_dir_lib.SUMMARY)):
      train_lib.pair_summary(run.run_dir, run.config)  # killed just before writing it
    return "skipped"
  with run_dir_lib.own(run.run_dir):  # one owner: a second sweep over the same folder is refused
    _write_record(run, spec_name)
    if run.mode == "pair":  # run_pair resumes each branch from its own checkpoints
      for branch in ("ppo", "tpo"):
        _drop_stale_logs(os.path.join(run.run_dir, branch))
      train_lib.run_pair(run.config, run.run_dir, progress=progress)
    else:
      _drop_stale_logs(run.run_dir)
      phases = ("ppo",) if run.mode == "ppo" else ("ppo", "tpo")
      record = {**run.config.to_dict(), "mode": run.mode, "phases": list(phases)}
      run_dir_lib.write_record(run.run_dir, record)
      train_lib.train(run.config, run.run_dir, phases, resume=status == "resume", progress=progress)
  return "resumed" if status == "resume" else "ran"


def print_plan(spec: Spec, runs: list[Run], out: str, file=None) -> None:
  """One line per run (status, what, cost) and the total of what is left to run."""
  file = file or sys.stdout
  points = math.prod(len(v) for v in spec.axes.values())
  print(
    f"plan {spec.name}: mode {spec.mode}, preset {runs[0].config.preset}, "
    f"{len(spec.envs)} envs x {points} grid points x {len(spec.seeds)} seeds"
    f"{' (vmapped)' if spec.vmap_seeds else ''} = {len(runs)} runs -> {out}",
    file=file,
  )
  rows, left, counts = [], [], {"done": 0, "resume": 0, "new": 0}
  for run in runs:
    status, cost = run_status(run), estimate(run.config, run.mode)
    counts[status] += 1
    if status != "done":
      left.append(cost)
    seeds = ",".join(map(str, run.seeds))
    rows.append(
      (
        status,
        run.env,
        run.label,
        f"seed {seeds}",
        f"PPO {cost.ppo_iterations} + TPO {cost.tpo_iterations} it",
        f"{_si(cost.env_steps)} steps + {_si(cost.search_steps)} search",
        f"~{_duration(cost.seconds)}",
        os.path.relpath(run.run_dir),
      )
    )
  widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]) - 1)]
  for r in rows:
    print(
      "  " + "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)) + "  " + r[-1],
      file=file,
    )
  per_env = {run.env: ms_per_batched_step(run.config) for run in runs}
  ms = ", ".join(f"{e} {v:g}" for e, v in per_env.items())
  print(
    f"total: {len(runs)} runs ({counts['done']} done, {counts['resume']} to resume, "
    f"{counts['new']} new); left to run (resumed ones in full): "
    f"{_si(sum(c.env_steps for c in left))} env steps + "
    f"{_si(sum(c.search_steps for c in left))} search steps, "
    f"{_si(sum(c.batched_steps for c in left))} batched env calls, "
    f"~{_duration(sum(c.seconds for c in left))} on {ESTIMATE_DEVICE}, one run at a time "
    f"(ms per batched env step: {ms}; SGD and compiles not counted)",
    file=file,
  )


def run_sweep(
  spec: Spec, out: str, dry_run: bool = False, progress: bool = False, report: bool = True
) -> list[tuple[Run, str]]:
  """Validates and plans the whole grid, then runs what is not finished, in order.

  Returns (run, outcome) pairs: outcome 'skipped', 'resumed', 'ran', 'planned' (dry run) or
  'failed: <message>' (a TrainError or CheckpointError; the sweep goes on with the next run).
  """
  runs = plan(spec, out)
  print_plan(spec, runs, out)
  if dry_run:
    return [(run, "planned") for run in runs]
  os.makedirs(out, exist_ok=True)
  with open(os.path.join(out, "sweep.json"), "w") as f:
    json.dump(sweep_record(spec, out), f, indent=2)
  results = []
  for i, run in enumerate(runs):
    head = f"[{i + 1}/{len(runs)}] {run.env} {run.label} seed {','.join(map(str, run.seeds))}"
    start = time.time()
    try:
      outcome = execute(run, spec.name, progress)
    except (train_lib.TrainError, checkpoint_lib.CheckpointError) as e:
      outcome = f"failed: {e}"
    print(
      f"{head}: {outcome}"
      + ("" if outcome == "skipped" else f" ({_duration(time.time() - start)})"),
      flush=True,
    )
    results.append((run, outcome))
  failed = [r for r, o in results if o.startswith("failed")]
  if report:
    report_lib.write_report(out)
  print(
    f"sweep {spec.name}: {len(results) - len(failed)} of {len(results)} runs finished"
    + (f"; {len(failed)} failed (rerun to retry them)" if failed else "")
  )
  return results


# ------------------------------------------------------------------------------------------------
# Command line.


_Parser = cli.Parser  # one-line errors; negative numbers parse as values


def build_parser() -> argparse.ArgumentParser:
  p = _Parser(prog="python -m tpo_jax.sweep", description=__doc__.split("\n")[0])
  sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
  r = sub.add_parser(
    "run",
    help="run (or resume) every run of a spec's grid",
    usage="%(prog)s SPEC [--dry-run] [--small] [--out OUT] [--envs ENVS] [--seeds SEEDS] "
    "[--config FILE.json] [--set FIELD=VALUE ...] [--FIELD VALUE ...]",
  )
  r.add_argument("spec", help="a spec JSON file, e.g. experiments/table3.json")
  r.add_argument(
    "--out",
    default=None,
    help="results folder (default: the spec's out, else experiments/results/NAME)",
  )
  r.add_argument("--small", action="store_true", help="smoke-preset sizes: minutes on CPU")
  r.add_argument("--dry-run", action="store_true", help="print the plan and its cost only")
  r.add_argument("--envs", default=None, help="comma-separated envs, replacing the spec's")
  r.add_argument("--seeds", default=None, help="e.g. 0,1,2 or 0-4, replacing the spec's")
  r.add_argument("--preset", default=None, help="replacing the spec's preset")
  r.add_argument("--mode", default=None, help="pair, tpo or ppo, replacing the spec's mode")
  r.add_argument(
    "--config",
    default=None,
    metavar="FILE.json",
    help="JSON object of config fields, as train's --config (e.g. "
    "experiments/configs/paper_literal.json); the flags and --set override it",
  )
  r.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="FIELD=VALUE",
    help="override a config field (an axis: that value only); repeatable; the same as --FIELD "
    "VALUE below",
  )
  r.add_argument(
    "--no-progress",
    action="store_true",
    help="no progress bar per run (default: one when stdout is a terminal)",
  )
  r.add_argument("--no-report", action="store_true", help="skip the report at the end")
  cli.add_config_flags(
    r,
    skip=tuple(_RESERVED),
    title="config fields (each overrides the spec's; an axis takes that value alone)",
  )
  g = sub.add_parser("report", help="figures and tables from saved results, nothing rerun")
  g.add_argument("results", nargs="+", help="results folders of sweeps")
  g.add_argument(
    "--dry-run",
    action="store_true",
    help="list the report/ folders it would write, and what they hold now; writes nothing",
  )
  return p


def _fields(args: argparse.Namespace) -> dict[str, Any]:
  """{field: value} of the --config file, then the --FIELD flags (a field given both as a flag
  and as --set is refused: one value each)."""
  fields = config_lib.load_file(args.config) if args.config else {}
  flags = {n: getattr(args, n) for n in config_lib.FIELDS if getattr(args, n, None) is not None}
  for item in args.set:
    name = item.partition("=")[0].strip()
    if name in flags:
      _fail(f"--{name} and --set {item}: give {name} once")
  for key in ("preset", "mode"):
    if getattr(args, key) is not None:
      flags[key] = getattr(args, key)
  return {**fields, **flags}


def report_plan(results: list[str], file=None) -> None:
  """What `report` would write (--dry-run): each folder's runs and its report/ files now. Raises
  ReportError where `report` would (a folder missing, or holding no run), after the list."""
  file = file or sys.stdout
  total_runs, replaced, refused = 0, 0, []
  for folder in results:
    if not os.path.isdir(folder):
      raise report_lib.ReportError(f"results folder {folder} does not exist")
    runs = 0
    for _, dirs, files in os.walk(folder):
      dirs[:] = [d for d in dirs if d not in ("report", "checkpoints", "tb")]  # as the report
      runs += "run.json" in files
    if not runs:
      refused.append(folder)
      print(f"  {folder}: no runs (no run.json): the report refuses it", file=file)
      continue
    report_dir = os.path.join(folder, "report")
    old = sorted(os.listdir(report_dir)) if os.path.isdir(report_dir) else []
    total_runs, replaced = total_runs + runs, replaced + len(old)
    print(
      f"  {report_dir}: {runs} runs; "
      + (f"rewrites its {len(old)} files" if old else "a new folder"),
      file=file,
    )
  print(
    f"report: {len(results) - len(refused)} results folders ({total_runs} runs) -> their "
    f"report/ folders, {replaced} existing files rewritten; nothing rerun",
    file=file,
  )
  if refused:
    raise report_lib.ReportError(
      f"no runs under {refused[0]} (no run.json found)"
      + (f", nor under {len(refused) - 1} more" if len(refused) > 1 else "")
    )


def main(argv: list[str] | None = None) -> int:
  cli.silence_import_noise()
  try:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    if args.command == "report":
      if args.dry_run:
        report_plan(args.results)
        return 0
      for results in args.results:
        report_lib.write_report(results)
      return 0
    spec = apply_cli(
      load_spec(args.spec), args.envs, args.seeds, args.set, args.small, _fields(args)
    )
    out = args.out or default_out(spec)
    if not args.dry_run:
      cli.enable_compilation_cache()
      cli.silence_import_noise(import_mujoco=any(e in envs_lib.MJX_ENVS for e in spec.envs))
    progress = sys.stdout.isatty() and not args.no_progress
    results = run_sweep(
      spec, out, dry_run=args.dry_run, progress=progress, report=not args.no_report
    )
  except (config_lib.ConfigError, report_lib.ReportError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print(
      "interrupted: the current run saved a checkpoint; rerun the same command to resume",
      file=sys.stderr,
    )
    return 130
  return 1 if any(o.startswith("failed") for _, o in results) else 0


if __name__ == "__main__":
  sys.exit(main())
