"""experiments/results/: INDEX.md is what `python -m tpo_jax.results_index` writes and lists every
folder, each in a group; every sweep.json is typed and relative; no spec's results folder holds a
run of other settings, so a sweep of the current defaults never stops on an older one. Nothing
trains or compiles."""

import dataclasses
import glob
import json
import os

import pytest

from tpo_jax import config as config_lib
from tpo_jax import results_index, sweep

REPO = results_index.REPO
FOLDERS = results_index.folders()
SPECS = sorted(p for p in glob.glob(os.path.join(REPO, "experiments", "*.json")))
SWEEP_SPECS = [p for p in SPECS if "envs" in json.load(open(p))]


def test_index_is_current_and_lists_every_folder():
  with open(os.path.join(REPO, results_index.RESULTS, results_index.INDEX)) as f:
    committed = f.read()
  assert committed == results_index.render(), (
    "experiments/results/INDEX.md is not what the folders give: run `make index`"
  )
  missing = [p for p in FOLDERS if f"[`{p}/`]({p}/)" not in committed]
  assert FOLDERS and not missing, missing


def test_every_folder_is_in_a_group():
  outside = [p for p in FOLDERS if p.split(os.sep)[0] not in results_index.GROUPS]
  assert not outside, (
    f"{outside}: move them into a group of experiments/results/ ({', '.join(results_index.GROUPS)})"
    " with git mv, then run `make index`"
  )


def _typed(field, value):
  return json.loads(json.dumps(config_lib.coerce(field, value)))


@pytest.mark.parametrize("path", [p for p in FOLDERS if results_index.load_entry(p).sweep])
def test_sweep_json_is_typed_and_relative(path):
  entry = results_index.load_entry(path)
  data = entry.sweep
  assert data["out"] == os.path.join(results_index.RESULTS, path), "out: the folder's own place"
  values = list(data["overrides"].items())
  values += [(k, v) for k, vs in data["axes"].items() for v in vs]
  for field, value in values:
    typed = _typed(field, value)
    assert value == typed and type(value) is type(typed), f"{field}: {value!r} (a {typed!r})"
  commits = [c.commit for c in results_index.DEFAULTS_HISTORY]
  assert data.get("defaults_of") in commits
  if results_index.is_superseded(entry):
    assert data["defaults_of"] != results_index.current_defaults()
    assert data.get("superseded_by") in commits


@pytest.mark.parametrize("path", SWEEP_SPECS, ids=os.path.basename)
def test_spec_writes_where_no_other_run_lies(path):
  """A spec's own out, in a group and outside superseded/, plans without "holds a different run"
  for its seeds and for every seed set that lies there."""
  spec = sweep.load_spec(path)
  out = sweep.default_out(spec)
  parts = os.path.relpath(out, results_index.RESULTS).split(os.sep)
  assert parts[0] in results_index.GROUPS and results_index.SUPERSEDED not in parts, out
  out = os.path.join(REPO, out)
  seed_sets = {spec.seeds}
  for record in glob.glob(os.path.join(out, "**", "run.json"), recursive=True):
    seed_sets.add(tuple(json.load(open(record))["seeds"]))
  for seeds in seed_sets:
    sweep.plan(dataclasses.replace(spec, seeds=seeds), out)


def test_sweep_records_typed_values_relative_out_and_provenance(monkeypatch):
  monkeypatch.chdir(REPO)
  spec = sweep.load_spec(os.path.join(REPO, "experiments", "cpu_suite.json"))
  spec = sweep.apply_cli(
    spec, seeds="1000-1004", sets=["replay_iterations=0", "sigma_target=policy", "mean_child=true"]
  )
  record = sweep.sweep_record(spec, os.path.join(REPO, sweep.default_out(spec)))
  assert record["out"] == "experiments/results/proving_ground/cpu_suite"
  assert record["seeds"] == [1000, 1001, 1002, 1003, 1004]
  assert record["overrides"]["replay_iterations"] == 0
  assert record["overrides"]["mean_child"] is True
  assert record["overrides"]["sigma_target"] == "policy"
  assert record["defaults_of"] == results_index.current_defaults()
  assert record["machine"]["device"] and isinstance(record["ran"]["commit"], str)
  json.dumps(record)
  # The index reads it back: against the spec and today's defaults, the three --set values.
  run = results_index.RunInfo(
    "x", "pendulum", spec.seeds, "pair", sweep.plan(spec, "/nonexistent")[0].config.to_dict(), ""
  )
  diff = results_index.differences(run, results_index.specs()["cpu_suite"], record["defaults_of"])
  assert diff == {"replay_iterations": 0, "mean_child": True, "sigma_target": "policy"}


def test_defaults_history_ends_at_todays_defaults():
  """The last recorded value of every field the history names is the one config.py has now (a
  change of a default adds its entry to DEFAULTS_HISTORY)."""
  latest = {}
  for change in results_index.DEFAULTS_HISTORY:
    latest.update({(change.env, k): after for k, (_, after) in change.changes.items()})
  for (env, field), value in latest.items():
    if env:
      assert config_lib.ENV_DIFFS[env]["*"][field] == value, (env, field)
    else:
      assert config_lib.BASE.get(field) == value, field
  # Older defaults: a run of its day, read against them, differs in nothing.
  old = results_index.DEFAULTS_HISTORY[-2].commit
  overrides = results_index.day_overrides(old, "pendulum")
  config = config_lib.make("pendulum", "paper", overrides).to_dict()
  run = results_index.RunInfo("x", "pendulum", (0,), "pair", config, "")
  assert results_index.differences(run, None, old) == {}
  assert results_index.differences(run, None, results_index.current_defaults()) == {
    "replay_iterations": 0,
    "sigma_target": "policy",
  }
