"""`python -m tpo_jax.results_index` (`make index`): experiments/results/INDEX.md, from the folders.

    python -m tpo_jax.results_index              # writes experiments/results/INDEX.md
    python -m tpo_jax.results_index --check      # exit 1 where INDEX.md is not what it would write
    python -m tpo_jax.results_index --normalise  # sweep.json files as the sweep writes them now

Every results folder is in a group (`GROUPS`), the results of superseded defaults in the group's
`superseded/` folder. One row per folder: the spec it ran, its overrides against that spec (as
the spec reads now) and the defaults of its day (`DEFAULTS_HISTORY`), its envs and seed sets (from
its run.json files, or a hand-run folder's config.json files), the machine, the date and commit its
results landed, the docs citing it (file and section) and its status: current (a spec in
experiments/ reproduces every run of it with today's defaults), superseded, an ablation, or runs
of train.py that its README describes. JAX-free but for config.py's import; nothing compiles.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import glob
import json
import os
import re
import subprocess
import sys
from typing import Any

from tpo_jax import config as config_lib

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join("experiments", "results")
INDEX = "INDEX.md"
SUPERSEDED = "superseded"
# The groups of experiments/results/, in INDEX.md's order.
GROUPS = {
  "proving_ground": (
    "The CPU proving ground (`experiments/cpu_suite*.json`: pendulum, mountaincar, point and the"
    " small MJX tasks) with the current defaults on every seed set, and the new tasks' PPO runs."
    " `superseded/`: the same suites with the defaults of their day, since replaced."
  ),
  "ablations": (
    "A few settings changed against the proving ground's defaults of their day (the overrides"
    " column), on the suites' seed sets: the variants that were measured against them."
  ),
  "mujoco": (
    "The paper's MuJoCo tasks on MJX (hopper): pairs, probes from a switch checkpoint, and PPO"
    " under other solver settings. `superseded/`: pairs with the defaults of their day."
  ),
}
# Settings that change what is evaluated or kept, not what trains: a run that differs from a spec
# only in these is that spec's run.
EVAL_ONLY = frozenset(
  {"num_evals", "num_eval_envs", "eval_seed", "policy_average", "checkpoint_every", "max_to_keep"}
)
# Fields a run's folder and the spec's own keys set, not overrides.
NOT_OVERRIDES = frozenset({"env", "preset", "seed", "num_seeds", "run_dir", "num_devices"})
# Where a folder is cited: the READMEs, the reference and analysis (docs/), the dated log
# (experiments/log/), the ablations' write-ups.
DOCS = (
  "README.md",
  "BENCHMARKS.md",
  "docs/**/*.md",
  "experiments/log/*.md",
  "experiments/ablations/**/*.md",
  "experiments/results/**/README.md",
)


@dataclasses.dataclass(frozen=True)
class DefaultsChange:
  """A commit that changed a default: `changes` maps a flat Config field to (before, after), for
  every env (`env` ""), or in one env's ENV_DIFFS."""

  commit: str
  date: str
  what: str
  changes: dict[str, tuple[Any, Any]]
  env: str = ""


# Every change of a default since the first committed result, oldest first. A commit that changes
# a default adds its entry here (the sweep records the last one as `defaults_of`).
DEFAULTS_HISTORY = (
  DefaultsChange(
    "f1a2329", "2026-12-15", "reward normalisation on", {"normalize_rewards": (False, True)}
  ),
  DefaultsChange(
    "329e34e",
    "2026-12-15",
    "min-max Q in PUCT; sigma_TS the acting policy's std",
    {"q_transform": ("none", "minmax"), "sigma_target": ("visits", "policy")},
  ),
  DefaultsChange("fa56f7c", "2026-12-15", "clip_targets on", {"clip_targets": (False, True)}),
  DefaultsChange(
    "6dd944d", "2026-12-15", "clip_targets off again", {"clip_targets": (True, False)}
  ),
  DefaultsChange(
    "01638fe",
    "2026-12-15",
    "hopper on MJX solver 1 / 4 (its XML's 4 / 50 before)",
    {"solver_iterations": (0, 1), "solver_ls_iterations": (0, 4)},
    env="hopper",
  ),
  DefaultsChange(
    "28d1f2d",
    "2026-12-20",
    "the replay pair: M = 2 replayed searches, sigma_TS bounded (within 2% of the policy's std)",
    {"replay_iterations": (0, 2), "sigma_target": ("policy", "bounded")},
  ),
)


def current_defaults() -> str:
  return DEFAULTS_HISTORY[-1].commit


def defaults_change(commit: str) -> DefaultsChange | None:
  return next((c for c in DEFAULTS_HISTORY if c.commit == commit), None)


def superseded_by(defaults_of: str, envs=()) -> DefaultsChange | None:
  """The first change of a default after `defaults_of` that acts on `envs` (a change to one env's
  diff acts on that env alone; no envs: any change); None for the current defaults."""
  commits = [c.commit for c in DEFAULTS_HISTORY]
  if defaults_of not in commits:
    return None
  later = DEFAULTS_HISTORY[commits.index(defaults_of) + 1 :]
  return next((c for c in later if not envs or not c.env or c.env in envs), None)


def day_overrides(defaults_of: str, env: str) -> dict[str, Any]:
  """The overrides that turn today's defaults into those of `defaults_of` for `env`."""
  commits = [c.commit for c in DEFAULTS_HISTORY]
  reverts: dict[str, Any] = {}
  for change in reversed(DEFAULTS_HISTORY[commits.index(defaults_of) + 1 :]):
    if change.env in ("", env):
      reverts.update({k: before for k, (before, _) in change.changes.items()})
  return reverts


# ------------------------------------------------------------------------------------------------
# What the sweep records of where and when it ran.


def git_commit(repo: str = REPO) -> str:
  """The short commit of the code at `repo`, `+dirty` with tracked changes; "" without git."""

  def git(*args: str) -> str:
    return subprocess.run(
      ["git", "-C", repo, *args], capture_output=True, text=True, timeout=30, check=True
    ).stdout.strip()

  try:
    commit = git("rev-parse", "--short", "HEAD")
    return commit + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")
  except (OSError, subprocess.SubprocessError):
    return ""


def cpu_model() -> str:
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return line.partition(":")[2].strip()
  except OSError:
    pass
  import platform

  return platform.processor()


def provenance(device_kind: str, devices: int) -> dict[str, Any]:
  """sweep.json's record of the run: `ran` (UTC date, code commit), `machine`, `defaults_of`."""
  today = datetime.datetime.now(datetime.UTC).date().isoformat()
  return {
    "ran": {"date": today, "commit": git_commit()},
    "machine": {
      "device": device_kind,
      "devices": devices,
      "cpu": cpu_model(),
      "cores": os.cpu_count(),
    },
    "defaults_of": current_defaults(),
  }


# ------------------------------------------------------------------------------------------------
# The folders.


@dataclasses.dataclass(frozen=True)
class RunInfo:
  """One run of a folder: a sweep's run.json, or a hand-run folder's config.json."""

  name: str  # its folder, relative to the results folder
  env: str
  seeds: tuple[int, ...]
  mode: str
  config: dict
  device: str


@dataclasses.dataclass
class Entry:
  path: str  # relative to experiments/results
  group: str
  sweep: dict  # sweep.json ({} for a hand-run folder)
  meta: dict  # sweep.json, or a hand-run folder's folder.json
  runs: list[RunInfo]
  has_readme: bool


def folders(repo: str = REPO, tracked: bool = True) -> list[str]:
  """Every results folder, relative to experiments/results: <group>/<name>,
  <group>/superseded/<name>, or <name> for one outside the groups. `tracked`: those git tracks
  (what a clone has), where git answers; else whatever is on disk; `*-small` folders left out."""
  root = os.path.join(repo, RESULTS)
  paths = None
  if tracked:
    try:
      out = subprocess.run(
        ["git", "-C", repo, "ls-files", "-z", "--", RESULTS],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
      ).stdout
      paths = [os.path.relpath(os.path.join(repo, p), root) for p in out.split("\0") if p]
    except (OSError, subprocess.SubprocessError):
      paths = None
  if paths is None:
    paths = [
      os.path.relpath(os.path.join(d, f), root) for d, _, files in os.walk(root) for f in files
    ]
  found = set()
  for path in paths:
    parts = path.split(os.sep)
    if parts[0] not in GROUPS:
      depth = 1
    elif len(parts) > 2 and parts[1] == SUPERSEDED:
      depth = 3
    else:
      depth = 2
    if len(parts) > depth:  # a file inside a folder, not one beside the folders (INDEX.md)
      found.add(os.path.join(*parts[:depth]))
  return sorted(f for f in found if not f.endswith("-small"))


def _load(path: str) -> dict:
  if not os.path.isfile(path):
    return {}
  with open(path) as f:
    return json.load(f)


def _walk(folder: str):
  for root, dirs, files in os.walk(folder):
    dirs[:] = sorted(d for d in dirs if d not in ("report", "checkpoints", "tb"))
    yield root, files


def _runs(folder: str) -> list[RunInfo]:
  """A sweep folder's runs (run.json), else a hand-run folder's (the outermost config.json of each
  run: a pair's branches are one run)."""
  runs: list[RunInfo] = []
  if os.path.isfile(os.path.join(folder, "sweep.json")):
    for root, files in _walk(folder):
      if "run.json" in files:
        record = _load(os.path.join(root, "run.json"))
        runs.append(
          RunInfo(
            os.path.relpath(root, folder),
            record["env"],
            tuple(record["seeds"]),
            record["mode"],
            record["config"],
            record.get("device", "?"),
          )
        )
    return runs
  for root, files in _walk(folder):
    name = os.path.relpath(root, folder)
    if "config.json" not in files or any(name.startswith(r.name + os.sep) for r in runs):
      continue
    config = _load(os.path.join(root, "config.json"))
    if "env" in config:
      seed, count = config.get("seed", 0), config.get("num_seeds", 1)
      mode = config.get("mode", "?")
      runs.append(RunInfo(name, config["env"], tuple(range(seed, seed + count)), mode, config, ""))
  return runs


def load_entry(path: str, repo: str = REPO) -> Entry:
  folder = os.path.join(repo, RESULTS, path)
  parts = path.split(os.sep)
  sweep = _load(os.path.join(folder, "sweep.json"))
  meta = sweep or _load(os.path.join(folder, "folder.json"))
  group = parts[0] if parts[0] in GROUPS else ""
  has_readme = os.path.isfile(os.path.join(folder, "README.md"))
  return Entry(path, group, sweep, meta, _runs(folder), has_readme)


# ------------------------------------------------------------------------------------------------
# Specs, and what a run differs from.


def specs(repo: str = REPO) -> dict[str, dict]:
  """The sweep specs of experiments/*.json by name, with the path of each (`_path`)."""
  out = {}
  for path in sorted(glob.glob(os.path.join(repo, "experiments", "*.json"))):
    data = _load(path)
    if isinstance(data, dict) and "name" in data and "envs" in data:
      out[data["name"]] = {**data, "_path": os.path.relpath(path, repo)}
  return out


def spec_out(spec: dict) -> str:
  """The folder a spec writes to without --out (`sweep.default_out`)."""
  return spec.get("out") or os.path.join(RESULTS, spec["name"])


def _json(value: Any) -> Any:
  return json.loads(json.dumps(value))


def differences(run: RunInfo, spec: dict | None, defaults_of: str) -> dict[str, Any] | None:
  """The run's settings that differ from `spec`'s run of its env (None: no spec, the bare
  defaults) under the defaults of `defaults_of`; None where that config cannot be built."""
  overrides = {**day_overrides(defaults_of, run.env), **((spec or {}).get("overrides", {}))}
  try:
    reference = _json(
      config_lib.make(run.env, (spec or {}).get("preset", "paper"), overrides).to_dict()
    )
  except config_lib.ConfigError:
    return None
  return {
    k: v
    for k, v in run.config.items()
    if k in reference and k not in NOT_OVERRIDES and _json(v) != reference[k]
  }


def reproduced_by(run: RunInfo, all_specs: dict[str, dict], defaults_of: str = "") -> str | None:
  """The spec whose run of `run`'s env is `run` (evaluation settings aside) with the defaults of
  `defaults_of` (today's by default): a spec in experiments/ that runs it again."""
  for spec in all_specs.values():
    if run.env not in spec["envs"] or spec.get("mode", "pair") != run.mode:
      continue
    diff = differences(run, spec, defaults_of or current_defaults())
    if diff is not None and set(diff) <= EVAL_ONLY:
      return spec["_path"]
  return None


# ------------------------------------------------------------------------------------------------
# Cells.


def format_value(v: Any) -> str:
  if isinstance(v, bool):
    return str(v).lower()
  if isinstance(v, list | tuple):
    return ",".join(map(str, v))
  return str(v)


def _seed_span(seeds: tuple[int, ...]) -> str:
  """0-4 for consecutive seeds, else 0,3,7."""
  if len(seeds) > 1 and list(seeds) == list(range(seeds[0], seeds[0] + len(seeds))):
    return f"{seeds[0]}-{seeds[-1]}"
  return ",".join(map(str, seeds))


def seeds_cell(runs: list[RunInfo]) -> str:
  """The seed sets, once if every env ran the same, else per env."""
  by_env: dict[str, list[tuple[int, ...]]] = {}
  for run in runs:
    by_env.setdefault(run.env, [])
    if run.seeds not in by_env[run.env]:
      by_env[run.env].append(run.seeds)
  spans = {e: ", ".join(_seed_span(s) for s in sorted(v)) for e, v in sorted(by_env.items())}
  if len(set(spans.values())) == 1:
    return next(iter(spans.values()))
  return "; ".join(f"{e}: {s}" for e, s in spans.items())


def envs_cell(runs: list[RunInfo]) -> str:
  return ", ".join(dict.fromkeys(sorted(r.env for r in runs)))


def spec_of(entry: Entry, all_specs: dict[str, dict]) -> dict | None:
  return all_specs.get(entry.sweep.get("name", ""))


def spec_cell(entry: Entry, all_specs: dict[str, dict]) -> str:
  if not entry.sweep:
    return "train.py runs (README.md)" if entry.has_readme else "?"
  spec = spec_of(entry, all_specs)
  return f"`{spec['_path']}`" if spec else f"{entry.sweep.get('name', '?')} (no spec file)"


def overrides_cell(entry: Entry, all_specs: dict[str, dict]) -> str:
  """The runs' differences from their spec under the defaults of their day; runs that differ in
  them are named."""
  defaults_of = entry.meta.get("defaults_of", "")
  if not defaults_change(defaults_of):
    return "? (no defaults_of)"
  if not entry.sweep:
    names = ", ".join(r.name for r in entry.runs)
    return f"one per run, in README.md ({names})" if names else "README.md"
  spec = spec_of(entry, all_specs)
  groups: dict[str, list[RunInfo]] = {}
  for run in entry.runs:
    diff = differences(run, spec, defaults_of)
    text = "?" if diff is None else ", ".join(f"{k}={format_value(v)}" for k, v in diff.items())
    groups.setdefault(text or "none", []).append(run)
  if len(groups) == 1:
    return next(iter(groups))
  return "; ".join(f"{envs_cell(rs)} {seeds_cell(rs)}: {text}" for text, rs in groups.items())


def defaults_cell(entry: Entry) -> str:
  change = defaults_change(entry.meta.get("defaults_of", ""))
  return f"{change.commit} ({change.date})" if change else "?"


def machine_cell(entry: Entry) -> str:
  machine = entry.meta.get("machine")
  if isinstance(machine, str):
    return machine
  if isinstance(machine, dict):
    device = machine.get("device", "?")
    if machine.get("devices", 1) > 1:
      device += f" x{machine['devices']}"
    cpu = ", ".join(
      x for x in (machine.get("cpu", ""), machine.get("cores") and f"{machine['cores']} cores") if x
    )
    return f"{device} ({cpu})" if cpu else device
  devices = sorted({r.device for r in entry.runs if r.device})
  return ", ".join(devices) or "?"


def landed_cells(entry: Entry) -> tuple[str, str]:
  """The date and commit the results landed (`landed`, from `first_landed` where they landed over
  several commits), else when the sweep ran (`ran`)."""
  landed, ran = entry.meta.get("landed"), entry.meta.get("ran")
  if landed:
    first = entry.meta.get("first_landed")  # results that landed over several commits
    if first and first["date"] == landed["date"]:
      return landed["date"], f"{first['commit']} to {landed['commit']}"
    if first:
      return f"{first['date']} to {landed['date']}", f"{first['commit']} to {landed['commit']}"
    return landed.get("date", "?"), landed.get("commit", "?")
  if ran:
    return f"{ran.get('date', '?')} (ran)", ran.get("commit") or "?"
  return "?", "?"


def is_superseded(entry: Entry) -> bool:
  return SUPERSEDED in entry.path.split(os.sep)


def current_runs(entries: list[Entry], all_specs: dict[str, dict]) -> dict[tuple, list[str]]:
  """(spec, env, seeds) -> the folders outside superseded/ holding that spec's run with today's
  defaults."""
  out: dict[tuple, list[str]] = {}
  for entry in entries:
    if entry.sweep and not is_superseded(entry):
      for run in entry.runs:
        spec = reproduced_by(run, all_specs)
        if spec and entry.path not in out.setdefault((spec, run.env, run.seeds), []):
          out[(spec, run.env, run.seeds)].append(entry.path)
  return out


def status_cell(entry: Entry, all_specs: dict[str, dict], today: dict[tuple, list[str]]) -> str:
  """current (the specs that run it again), superseded (and the folders holding the same runs
  with today's defaults), ablation, or runs of train.py."""
  defaults_of = entry.meta.get("defaults_of", "")
  later = superseded_by(defaults_of, {r.env for r in entry.runs})
  if is_superseded(entry):
    by = entry.meta.get("superseded_by") or (later.commit if later else "?")
    found = []
    for run in entry.runs:
      key = (reproduced_by(run, all_specs, defaults_of), run.env, run.seeds)
      found += [p for p in today.get(key, []) if p not in found]
    now = ", ".join(f"`{p}/`" for p in found) or "not run with them"
    return f"**superseded** by {by}; today's defaults: {now}"
  if not entry.sweep:
    return "runs" + (f" (defaults since changed: {later.commit})" if later else "")
  reproducing = {reproduced_by(r, all_specs) for r in entry.runs}
  if entry.runs and None not in reproducing:
    return "**current**: " + ", ".join(f"`{p}`" for p in sorted(reproducing))
  return "ablation" + (f" (defaults since changed: {later.commit})" if later else "")


# ------------------------------------------------------------------------------------------------
# Citations.


def _doc_files(repo: str) -> list[str]:
  files = []
  for pattern in DOCS:
    files += sorted(glob.glob(os.path.join(repo, pattern), recursive=True))
  return list(dict.fromkeys(os.path.relpath(f, repo) for f in files))


def _sections(text: str) -> list[tuple[str, str]]:
  """(section heading, line) for every line of a markdown file outside code fences."""
  out, heading, fenced = [], "", False
  for line in text.splitlines():
    if line.startswith("```"):
      fenced = not fenced
    elif not fenced and re.match(r"#{1,6} ", line):
      heading = line.lstrip("#").strip()
    out.append((heading, line))
  return out


def citations(paths: list[str], repo: str = REPO) -> dict[str, list[str]]:
  """path -> `file § section` of every doc section that names the folder, as
  experiments/results/<path> or as <path> (relative to experiments/results)."""
  patterns = {
    p: re.compile(r"(?<![\w/.-])(?:experiments/results/)?" + re.escape(p) + r"(?![\w-])")
    for p in paths
  }
  found: dict[str, list[str]] = {p: [] for p in paths}
  for doc in _doc_files(repo):
    with open(os.path.join(repo, doc)) as f:
      sections = _sections(f.read())
    here = os.path.dirname(doc)
    for path, pattern in patterns.items():
      if os.path.join(RESULTS, path) == here:
        continue  # a folder's own README
      for heading, line in sections:
        if pattern.search(line):
          cite = f"{doc} § {heading}" if heading else doc
          if cite not in found[path]:
            found[path].append(cite)
  return found


# ------------------------------------------------------------------------------------------------
# INDEX.md.

COLUMNS = (
  "folder",
  "spec",
  "overrides against its spec and the defaults of its day",
  "defaults of its day",
  "envs",
  "seeds",
  "machine",
  "date",
  "commit",
  "cited in",
  "status",
)


def _cell(text: str) -> str:
  return text.replace("|", "\\|").replace("\n", " ")


def row(entry: Entry, all_specs: dict[str, dict], cited: list[str], today: dict) -> list[str]:
  date, commit = landed_cells(entry)
  return [
    f"[`{entry.path}/`]({entry.path}/)",
    spec_cell(entry, all_specs),
    overrides_cell(entry, all_specs),
    defaults_cell(entry),
    envs_cell(entry.runs),
    seeds_cell(entry.runs),
    machine_cell(entry),
    date,
    commit,
    "; ".join(cited) or "—",
    status_cell(entry, all_specs, today),
  ]


def _table(head: tuple[str, ...] | list[str], rows: list[list[str]]) -> list[str]:
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  return lines + ["| " + " | ".join(_cell(c) for c in r) + " |" for r in rows]


def render(repo: str = REPO, tracked: bool = True) -> str:
  paths = folders(repo, tracked)
  entries = [load_entry(p, repo) for p in paths]
  all_specs = specs(repo)
  cited = citations(paths, repo)
  lines = [
    "# experiments/results",
    "",
    "Written by `python -m tpo_jax.results_index` (`make index`) from the folders themselves (their"
    " sweep.json and run.json, or a hand-run folder's folder.json and config.json files) and the"
    " docs that cite them; `tests/test_results_index.py` checks that it is current. Do not edit by"
    " hand.",
    "",
    "Overrides: every setting of a folder's runs that differs from its spec as the spec reads now,"
    " taken with the defaults of the folder's day (a run's folder and seeds aside; `none`: the"
    " spec's run). Status: **current** where a spec in `experiments/` runs every run of the folder"
    " again with today's defaults (evaluation settings aside: "
    + ", ".join(f"`{k}`" for k in sorted(EVAL_ONLY))
    + "); **superseded** for a spec's runs with defaults since replaced (each group's"
    " `superseded/` folder), beside the folders that hold the same runs with today's defaults;"
    " ablation for any other sweep, and runs for a folder of train.py runs that its README.md"
    " describes, each with the change of defaults since. Machine: the device of its runs, and the"
    " CPU and its cores where the commit or the write-up that landed them names them. Date and"
    " commit: where the folder's results landed in git (first to last where they landed in"
    " several commits), or when and at which commit a sweep ran, as the sweep records it now.",
    "",
    "## Groups",
    "",
    *[f"- `{g}/`: {text}" for g, text in GROUPS.items()],
    "",
    "## Where the specs write",
    "",
    "Each spec of `experiments/` names its results folder (`out`; `--out` overrides it). None of"
    " them holds results of older defaults: those are under `superseded/`, so a spec's sweep with"
    " the current defaults never meets a folder of another run.",
    "",
    *_table(
      ("spec", "out", "there now"),
      [
        [f"`{s['_path']}`", f"`{spec_out(s)}/`", _there(spec_out(s), paths)]
        for s in all_specs.values()
      ],
    ),
    "",
    "## The defaults of each day",
    "",
    *_table(
      ("defaults", "date", "what changed", "fields (before → after)"),
      [
        [
          c.commit,
          c.date,
          c.what,
          ", ".join(
            f"{k}: {format_value(a)} → {format_value(b)}" for k, (a, b) in c.changes.items()
          )
          + (f" ({c.env})" if c.env else ""),
        ]
        for c in DEFAULTS_HISTORY
      ],
    ),
  ]
  today = current_runs(entries, all_specs)
  sections = [(g, s, f"`{g}/{SUPERSEDED}/`" if s else f"`{g}/`") for g in GROUPS for s in (0, 1)]
  for group, superseded, title in [*sections, ("", False, "Outside the groups")]:
    rows = [
      row(e, all_specs, cited[e.path], today)
      for e in entries
      if e.group == group and is_superseded(e) == bool(superseded)
    ]
    if rows:
      lines += ["", f"## {title} ({len(rows)} folders)", "", *_table(COLUMNS, rows)]
  return "\n".join(lines) + "\n"


def _there(out: str, paths: list[str]) -> str:
  rel = os.path.relpath(out, RESULTS)
  return "committed results" if rel in paths else "nothing committed"


# ------------------------------------------------------------------------------------------------
# sweep.json as the sweep writes it now.


def normalised_sweep(sweep: dict, path: str) -> dict:
  """`sweep` with its overrides and axis values typed as their Config fields and `out` the
  folder's place in the repository (`path`, relative to experiments/results)."""

  def typed(field, value):
    return _json(config_lib.coerce(field, value)) if field in config_lib.FIELDS else value

  out = dict(sweep)
  out["overrides"] = {k: typed(k, v) for k, v in sweep.get("overrides", {}).items()}
  out["axes"] = {k: [typed(k, v) for v in vs] for k, vs in sweep.get("axes", {}).items()}
  out["out"] = os.path.join(RESULTS, path)
  return out


def normalise(repo: str = REPO) -> list[str]:
  """Rewrites every sweep.json that is not normalised; returns the folders changed."""
  changed = []
  for path in folders(repo, tracked=False):
    file = os.path.join(repo, RESULTS, path, "sweep.json")
    sweep = _load(file)
    if sweep and normalised_sweep(sweep, path) != sweep:
      with open(file, "w") as f:
        json.dump(normalised_sweep(sweep, path), f, indent=2)
        f.write("\n")
      changed.append(path)
  return changed


def _load_text(path: str) -> str:
  if not os.path.isfile(path):
    return ""
  with open(path) as f:
    return f.read()


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(
    prog="python -m tpo_jax.results_index", description=__doc__.split("\n")[0]
  )
  p.add_argument("--check", action="store_true", help="exit 1 where INDEX.md is not current")
  p.add_argument("--normalise", action="store_true", help="type and relativise sweep.json files")
  args = p.parse_args(argv)
  if args.normalise:
    for path in normalise():
      print(f"normalised {os.path.join(RESULTS, path, 'sweep.json')}")
  path = os.path.join(REPO, RESULTS, INDEX)
  text = render()
  if args.check:
    if _load_text(path) != text:
      print(f"{os.path.join(RESULTS, INDEX)} is not current: run make index", file=sys.stderr)
      return 1
    return 0
  with open(path, "w") as f:
    f.write(text)
  print(f"wrote {os.path.join(RESULTS, INDEX)}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
