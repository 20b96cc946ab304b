"""experiments/branch_ablation.py, the one-factor screens from a shared PPO prefix: a branch cut
off and resumed (`--resume`, for branches longer than one device call) ends where the same branch
run in one go ends, writes each of its rows once, and is not continued under other settings."""

import json
import os
import pickle
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
import branch_ablation  # noqa: E402

# Pendulum at a toy size: one seed, 2 PPO iterations, then the branch to iteration 7.
SPEC = {
  "name": "resume",
  "env": "pendulum",
  "seeds": 1,
  "key": 3,
  "switch": 2,
  "total": 7,
  "eval_envs": 2,
  "base": {
    "num_envs": 4,
    "unroll_length": 8,
    "minibatch_size": 8,
    "num_epochs": 1,
    "num_simulations": 2,
    "num_actions": 2,
    "episode_length": 16,
  },
  "branches": {"default": {}},
}


def _rows(path):
  with open(path) as f:
    return [json.loads(line) for line in f]


def test_a_resumed_branch_ends_where_one_run_ends(tmp_path, monkeypatch):
  monkeypatch.setattr(branch_ablation, "CACHE", str(tmp_path / "prefix"))
  whole = tmp_path / "whole.jsonl"
  branch_ablation.run(SPEC, str(whole))
  # Cut off: the same branch to iteration 6, its state saved after iteration 4's row and at its
  # end ...
  state = str(tmp_path / "branch" / "resume")
  cut = tmp_path / "cut.jsonl"
  branch_ablation.run({**SPEC, "total": 6}, str(cut), resume=state)
  with open(state + ".default.pkl", "rb") as f:
    _, first, settings = pickle.load(f)
  assert first == 6
  assert [r["it"] for r in _rows(cut) if r["branch"] == "default"] == [4, 5]
  # ... then continued to iteration 7 from that state, into the same rows file: the end of the
  # run made in one go.
  branch_ablation.run(SPEC, str(cut), resume=state)
  final = lambda rows: next(r for r in rows if r["branch"] == "default" and r["it"] == 6)
  one, resumed = final(_rows(whole)), final(_rows(cut))
  np.testing.assert_array_equal(one["eval"], resumed["eval"])
  np.testing.assert_array_equal(one["train/return"], resumed["train/return"])
  # The resumed run writes no row twice (the switch's neither), and its end is saved.
  rows = [(r["branch"], r["it"]) for r in _rows(cut)]
  assert rows == [("switch", 1), ("default", 4), ("default", 5), ("default", 6)]
  with open(state + ".default.pkl", "rb") as f:
    assert pickle.load(f)[1] == 7
  # A saved state is not continued under other settings, nor past the spec's end.
  with pytest.raises(SystemExit, match="other settings"):
    branch_ablation._restore(state + ".default.pkl", settings.replace("tpo", "ppo"), None, 2, 7)
  with pytest.raises(SystemExit, match="past iteration 6"):
    branch_ablation._restore(state + ".default.pkl", settings, None, 2, 6)


def test_bad_arguments_stop_with_one_line_before_anything_runs(tmp_path, monkeypatch):
  spec = tmp_path / "spec.json"
  spec.write_text(json.dumps(SPEC))
  (tmp_path / "broken.json").write_text("{not json")
  cases = [
    ([str(tmp_path / "missing.json")], "cannot be read"),
    ([str(tmp_path / "broken.json")], "cannot be read"),
    ([str(spec), "--only", "default,nope"], "names no branch of"),
  ]
  for argv, message in cases:
    monkeypatch.setattr(sys, "argv", ["branch_ablation.py", *argv])
    with pytest.raises(SystemExit) as stop:
      branch_ablation.main()
    text = str(stop.value.code)
    assert text.startswith("error: ") and message in text and "\n" not in text
  assert sorted(os.listdir(tmp_path)) == ["broken.json", "spec.json"]  # nothing written
