"""experiments/search_quality.py, the offline probe of what a search's targets are worth: it reads
the guard checkpoints (tests/data/<task>_ppo) and a branch ablation's prefix into the TPO state it
searches with, and scores the policy's mean after more training beside the targets."""

import os
import sys

import jax
import numpy as np

from tpo_jax import envs, train_step

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "experiments"))
import search_quality  # noqa: E402


def test_the_guard_checkpoints_load_into_a_tpo_state():
  """experiments/search_quality.py's default source is a guard checkpoint: a PPO state, which
  holds no replay rollouts, read into the TPO state the probe searches with (it once failed here
  with a shape mismatch, the replay's slot axis)."""
  c, _, state = search_quality.load("pendulum", None, {})
  assert c.num_seeds == 1 and c.replay_iterations > 0
  assert state.replay.obs.shape[0] == c.replay_iterations + 1
  assert not np.any(state.replay.valid)  # a PPO checkpoint brings no search rollouts
  # The parameters are the checkpoint's, not a fresh init's.
  fresh = train_step.make_train_step(c, envs.for_config(c), ("tpo",))[0](jax.random.PRNGKey(1))
  pairs = zip(jax.tree.leaves(state.params), jax.tree.leaves(fresh.params), strict=True)
  assert any(not np.allclose(a, b) for a, b in pairs)


def test_continued_means_are_the_policy_after_that_many_iterations():
  """gain/ppo_N scores the mean of the policy N PPO iterations on: the helper's actions at the
  roots move from the loaded policy's, and its N = 1 is the first of its N = 2 run's steps
  (one run, both recorded), the same as a separate N = 1 run."""
  c, env, state = search_quality.load("pendulum", None, {})
  nets = train_step.make_networks(c, env)
  roots = state.env_state  # the checkpoint's own 128 states
  before = search_quality._policy(nets, state)(roots.obs)[0]
  both = search_quality.continued_means(c, env, state, roots, "ppo", (1, 2))
  one = search_quality.continued_means(c, env, state, roots, "ppo", (1,))
  assert set(both) == {"ppo_1", "ppo_2"} and both["ppo_1"].shape == before.shape
  np.testing.assert_array_equal(both["ppo_1"], one["ppo_1"])
  assert float(np.max(np.abs(both["ppo_1"] - before))) > 0
  assert float(np.max(np.abs(both["ppo_2"] - both["ppo_1"]))) > 0


def test_search_actor_plays_what_training_and_evaluate_play():
  """experiments/search_actor.py's actors: its mean actor is training's deterministic evaluation
  (the same returns as evaluate's policy actor on the saved agent), its sample actor is the
  policy's own draw, and `vs_sample` is the search's paired difference from it."""
  import search_actor

  from tpo_jax import agent as agent_lib

  c, env, state = search_quality.load("pendulum", None, {})
  agent = search_actor.as_agent(c, env, state, "guard")
  actors = search_actor.policy_actors(agent)
  key = jax.random.PRNGKey(c.eval_seed)
  mean, _, _ = search_actor.play(env, actors["mean"], key, 4)
  saved = agent_lib.load_agent(os.path.join(search_quality.fixture.path("pendulum"), "checkpoints"))
  ref, _, _ = search_actor.play(env, agent_lib.policy_actor(saved), key, 4)
  np.testing.assert_allclose(mean, ref, rtol=1e-5)
  sample, _, _ = search_actor.play(env, actors["sample"], key, 4)
  assert not np.allclose(sample, mean)  # sigma > 0: a draw is not the mean
  act = agent_lib.search_actor(agent, env, c.search)
  search, lengths, _ = search_actor.play(env, act, key, 4)
  row = search_actor.summary(search, lengths, sample)
  assert row["vs_sample"] == float(np.mean(search - sample))
  assert row["length"] == env.episode_length  # pendulum never terminates


def test_search_actor_reads_a_checkpoint_as_the_guard_state(tmp_path):
  """`--checkpoint` (any run's seed, through agent.load_agent) plays what the guard's TrainState
  plays, actor by actor, on the same episodes; `--table` pairs each actor with the draws."""
  import json

  import search_actor

  guard = os.path.join(search_quality.fixture.path("pendulum"), "checkpoints")
  out_a, out_b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
  search_actor.main(["--task", "pendulum", "--episodes", "3", "--out", str(out_a)])
  search_actor.main(["--checkpoint", guard, "--episodes", "3", "--out", str(out_b)])
  rows_a = [json.loads(line) for line in out_a.read_text().splitlines()]
  rows_b = [json.loads(line) for line in out_b.read_text().splitlines()]
  assert [r["actor"] for r in rows_a] == ["mean", "sample", "default"]
  for a, b in zip(rows_a, rows_b, strict=True):
    np.testing.assert_allclose(a["returns"], b["returns"], atol=0.1)
  table = search_actor.table(str(out_a))
  assert f"{rows_a[2]['vs_sample']:+.0f}" in table and table.count("\n") == 4
