"""The jitted train step on the tiny env: it learns, is traced once, and is deterministic."""

import dataclasses
import functools
import json
import os

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpo_jax import config as config_lib
from tpo_jax import envs, train_step


def _point_config(**overrides):
  base = dict(
    num_envs=16,
    unroll_length=16,
    minibatch_size=64,
    num_epochs=4,
    total_steps=16 * 16 * 30,
    num_simulations=4,
    num_actions=4,
  )
  return config_lib.make("point", overrides={**base, **overrides})


@functools.cache
def _compiled(config, phases):
  env = envs.load("point", config.episode_length)
  init_fn, step_fn = train_step.make_train_step(config, env, phases)
  return env, jax.jit(init_fn), jax.jit(step_fn)


def _programs(config, phases=("ppo",)):
  """(env, jitted init_fn, jitted step_fn) of `config`, shared by every test of this module that
  asks for the same program: jit caches per function object, so a test that builds its own step
  traces and lowers it again (seconds on CPU) even where the persistent cache spares the compile.
  The programs read total_steps and switch_ratio only through step_scale (anneal_learning_rate),
  so without annealing, configs that differ only there share one program."""
  if not config.anneal_learning_rate:
    config = dataclasses.replace(config, total_steps=16 * 16 * 12, switch_ratio=0.5)
  return _compiled(config, tuple(phases))


def _run(config, phases=("ppo",), iterations=None, seed=0):
  _, init_fn, step_fn = _programs(config, phases)
  state = init_fn(jax.random.PRNGKey(seed))
  history = []
  for it in range(iterations or config.num_iterations):
    state, metrics = step_fn(state, jnp.asarray(it >= config.switch_iteration))
    history.append(jax.device_get(metrics))
  return state, history


def test_ppo_learns_the_point_env():
  # A random policy (std 1) scores about -20 per 50-step episode; the optimum is about -0.3.
  _, history = _run(_point_config())
  first, last = history[0]["train/return"], history[-1]["train/return"]
  assert first < -10.0
  # Measured on seed 0: -2.4 with reward normalisation on (-2.06 +- 0.1 over seeds 0-5 without);
  # -3.0 leaves room for the seed and is still far above a random policy (-20).
  assert last > -3.0, f"PPO only reached {last}"


def test_same_seed_same_metrics():
  c = _point_config(total_steps=16 * 16 * 3)
  _, a = _run(c)
  # A second program of the same config: the same metrics, bit for bit.
  env = envs.load("point", c.episode_length)
  init_fn, step_fn = train_step.make_train_step(c, env, ("ppo",))
  state, step_fn = jax.jit(init_fn)(jax.random.PRNGKey(0)), jax.jit(step_fn)
  for it, ma in enumerate(a):
    state, mb = step_fn(state, jnp.asarray(it >= c.switch_iteration))
    for k in ma:
      np.testing.assert_array_equal(ma[k], mb[k], err_msg=k)
  _, other = _run(c, seed=1)
  assert other[-1]["train/return"] != a[-1]["train/return"]


def test_train_step_is_traced_once():
  c = _point_config(total_steps=16 * 16 * 4)
  env, init_fn, _ = _programs(c)
  _, step_fn = train_step.make_train_step(c, env, ("ppo",))
  step_fn = jax.jit(chex.assert_max_traces(step_fn, n=1))
  state = init_fn(jax.random.PRNGKey(0))
  for _ in range(4):
    state, _ = step_fn(state, jnp.asarray(False))
  chex.clear_trace_counter()


def test_seeds_vmap_in_one_program():
  c = _point_config(total_steps=16 * 16 * 2)
  env = envs.load("point", c.episode_length)
  init_fn, step_fn = train_step.make_train_step(c, env, ("ppo",))
  keys = jax.random.split(jax.random.PRNGKey(0), 3)
  states = jax.jit(jax.vmap(init_fn))(keys)
  states, metrics = jax.jit(jax.vmap(step_fn, in_axes=(0, None)))(states, jnp.asarray(False))
  assert metrics["ppo/policy_loss"].shape == (3,)
  # Seed 0 of the vmapped run equals a run of that key alone (the module's program of c).
  _, single_init, single_step = _programs(c)
  single, m0 = single_step(single_init(keys[0]), jnp.asarray(False))
  np.testing.assert_allclose(metrics["ppo/policy_loss"][0], m0["ppo/policy_loss"], rtol=1e-5)


def test_every_seed_is_evaluated_on_the_same_episodes():
  """Common random numbers: the deterministic evaluation of every vmapped seed (and of both
  branches of a pair) starts from the same episodes, chosen by eval_seed alone, so two equal
  policies score equally and a P(TPO > PPO) over seeds compares policies, not start states."""
  from tpo_jax import train as train_cli

  def per_seed(eval_seed, train_seed):
    c = _point_config(num_seeds=2, eval_seed=eval_seed, seed=train_seed, num_eval_envs=8)
    env, init_fn, _ = _programs(_point_config())  # init_fn reads neither seeds nor eval settings
    one = init_fn(jax.random.PRNGKey(0))
    twins = jax.tree.map(lambda x: jnp.stack([x, x]), one)  # two seeds with equal policies
    return np.asarray(train_cli._make_evaluator(c, env)(twins)["eval/return"])

  a = per_seed(10_000, 0)
  assert a.shape == (2,) and a[0] == a[1]
  np.testing.assert_array_equal(per_seed(10_000, 1000), a)  # the training seed plays no part
  assert per_seed(7, 0)[0] != a[0]  # other episodes


def test_phases_validated():
  c = _point_config()
  with pytest.raises(ValueError, match="phases"):
    train_step.make_train_step(c, envs.load("point"), ("sac",))


# ---- Phase 2: TPO -------------------------------------------------------------------------------


def _tpo_config(**overrides):
  return _point_config(num_simulations=8, num_actions=8, **overrides)


def test_phase_switches_at_rho():
  from tpo_jax import train as train_cli

  c = _tpo_config(total_steps=16 * 16 * 10, switch_ratio=0.3)
  assert c.num_iterations == 10 and c.switch_iteration == 3
  flags = [train_cli._uses_search(("ppo", "tpo"), i, c.switch_iteration) for i in range(10)]
  assert flags == [False] * 3 + [True] * 7  # Algorithm 1: iteration <= ρ·N is PPO (1-based)
  assert not any(train_cli._uses_search(("ppo",), i, 3) for i in range(10))
  assert all(train_cli._uses_search(("tpo",), i, 3) for i in range(10))
  # And the jitted step really runs the branch it is told to.
  _, history = _run(c, phases=("ppo", "tpo"), iterations=5)
  assert [float(m["train/phase_tpo"]) for m in history] == [0, 0, 0, 1, 1]
  assert all(float(m["tpo/policy_loss"]) == 0.0 for m in history[:3])
  assert all(float(m["tpo/policy_loss"]) > 0.0 for m in history[3:])
  assert all(float(m["search/chosen_visits"]) >= 1.0 for m in history[3:])


def test_the_switch_notes_a_critic_that_explains_little():
  from tpo_jax import train as train_cli

  rows = [
    {"train/iteration": i, "value/explained_variance": ev}
    for i, ev in enumerate([0.9, 0.9, 0.8, 0.2, 0.1, 0.0, -0.1, 0.99], start=1)
  ]
  # The last 5 PPO iterations up to the switch (3..7): mean(0.8, 0.2, 0.1, 0.0, -0.1) = 0.2.
  assert train_cli.critic_at_switch(rows, 7) == pytest.approx(0.2)
  assert "explains 0.20 of the return's variance" in train_cli.critic_note(0.2)
  assert train_cli.critic_at_switch(rows, 5) == pytest.approx(0.58)  # 0.9 .. 0.1
  assert train_cli.critic_note(0.58) is None
  assert train_cli.critic_at_switch(rows[:0], 7) is None and train_cli.critic_note(None) is None


def test_combined_step_traced_once_per_phase_configuration():
  c = _tpo_config(total_steps=16 * 16 * 4)
  env, init_fn, _ = _programs(c, ("ppo", "tpo"))
  _, step_fn = train_step.make_train_step(c, env, ("ppo", "tpo"))
  step_fn = jax.jit(chex.assert_max_traces(step_fn, n=1))
  state = init_fn(jax.random.PRNGKey(0))
  for use_search in (False, True, False, True):  # switching phase does not retrace
    state, _ = step_fn(state, jnp.asarray(use_search))
  chex.clear_trace_counter()


def _tpo_gain_on_point(**overrides):
  """Deterministic eval return of a lightly trained PPO policy on `point` (6 iterations of 256
  steps: its std is still ~1) and after 6 TPO iterations from it."""
  from tpo_jax import rollout

  c = _tpo_config(total_steps=16 * 16 * 12, switch_ratio=0.5, **overrides)
  env, init_fn, step_fn = _programs(c, ("ppo", "tpo"))
  nets = train_step.make_networks(c, env)

  @jax.jit
  def eval_return(state):
    act = lambda k, obs, s: (nets.policy(state.params, obs)[0], {})
    return rollout.evaluate(env, act, state.obs_stats, jax.random.PRNGKey(99), 32)["eval/return"]

  state = init_fn(jax.random.PRNGKey(0))
  for _ in range(c.switch_iteration):  # a lightly trained PPO policy: the "checkpoint"
    state, _ = step_fn(state, jnp.asarray(False))
  before = float(eval_return(state))
  for _ in range(c.switch_iteration, c.num_iterations):
    state, _ = step_fn(state, jnp.asarray(True))
  return before, float(eval_return(state))


# The paper-literal reading (experiments/configs/paper_literal.json): visit-weighted sigma_TS,
# raw Q, no reward normalisation.
PAPER_LITERAL = json.load(
  open(
    os.path.join(os.path.dirname(__file__), "..", "experiments", "configs", "paper_literal.json")
  )
)


def test_tpo_improves_on_the_ppo_checkpoint_it_starts_from():
  """The paper-literal reading (paper_literal.json: its targets, each iteration's search fitted
  alone, M = 0) lifts a lightly trained point policy. With a replay of two past searches (M = 2:
  three searches fitted each iteration, so σ_TS's pull gets three times the Adam steps) the same
  targets collapse σ faster and the mean falls instead (measured -1.47 -> -4.87)."""
  assert PAPER_LITERAL["replay_iterations"] == 0
  before, after = _tpo_gain_on_point(**PAPER_LITERAL)
  # Measured: -1.47 -> -0.41 (the optimum is about -0.3 per 50-step episode).
  assert after > before + 0.3, (before, after)


@pytest.mark.xfail(
  strict=True,
  reason="known shortfall (docs/fidelity.md): after 6 PPO "
  "iterations the critic explains none of the return's variance (-0.26), the "
  "search ranks children by r + gamma v(s') and the default TPO phase degrades "
  "the mean: -1.36 -> -24.9 measured (-21.5 with M = 0 and sigma_TS the policy's std; PPO"
  " continued: -0.22)",
)
def test_default_tpo_improves_on_a_lightly_trained_point_policy():
  before, after = _tpo_gain_on_point()
  assert after > before + 0.3, (before, after)


def test_replay_resized_keeps_the_newest_rollouts_in_order():
  # Slots hold rollouts tagged 1..5 pushed into a buffer of 3: slots [4, 5, 3], cursor 2.
  replay = train_step.Replay.init(3, 1, 1, 1, 1)
  for tag in range(1, 6):
    replay = replay.replace(
      obs=replay.obs.at[replay.cursor].set(tag),
      valid=replay.valid.at[replay.cursor].set(1.0),
      cursor=(replay.cursor + 1) % 3,
    )
  tags = lambda r: r.obs[:, 0, 0, 0].tolist()
  assert tags(replay) == [4, 5, 3] and int(replay.cursor) == 2
  bigger = replay.resized(5)  # oldest first, two empty slots after them, next write at 3
  assert tags(bigger) == [3, 4, 5, 0, 0] and bigger.valid.tolist() == [1, 1, 1, 0, 0]
  assert int(bigger.cursor) == 3
  smaller = replay.resized(2)  # the newest two; the next write overwrites the older, 4
  assert tags(smaller) == [4, 5] and smaller.valid.tolist() == [1, 1]
  assert int(smaller.cursor) == 0
  empty = train_step.Replay.init(1, 1, 1, 1, 1).resized(3)  # a PPO checkpoint's buffer
  assert empty.valid.tolist() == [0, 0, 0] and empty.obs.shape == (3, 1, 1, 1)


def _replay_config():
  return _tpo_config(total_steps=16 * 16 * 4, replay_iterations=1, tpo_ppo_coef=1.0)


def _tpo_data(config, nets):
  """train_step.tpo_data, jitted (op by op it takes seconds)."""
  return jax.jit(functools.partial(train_step.tpo_data, config, nets))


def test_replay_keeps_raw_observations_normalised_with_current_statistics():
  """A stored rollout must be seen through the statistics of the iteration that trains on it."""
  from tpo_jax import normalizer

  # The program of the next test (which adds the PPO term; the replay is the same).
  c = _replay_config()
  env, init_fn, step_fn = _programs(c, ("tpo",))
  state = init_fn(jax.random.PRNGKey(0))
  first_obs = state.env_state.obs
  state, _ = step_fn(state, jnp.asarray(True))
  np.testing.assert_allclose(state.replay.obs[0, 0], first_obs)  # raw, not normalised
  state, _ = step_fn(state, jnp.asarray(True))
  nets = train_step.make_networks(c, env)
  data = _tpo_data(c, nets)(state.params, state.obs_stats, state.reward_stats, state.replay)
  np.testing.assert_allclose(
    data.obs[0, 0], normalizer.normalize(state.obs_stats, first_obs), rtol=1e-6
  )
  assert float(jnp.min(data.weight)) == 1.0  # both slots hold a rollout


def test_tpo_ppo_term_sees_the_current_rollout_with_the_searching_policy():
  """tpo_ppo_coef > 0: the PPO term's samples are the slot just pushed, their log-probability is
  the searching policy's of the played child, and the step reports the surrogate."""
  from tpo_jax import networks as networks_lib
  from tpo_jax import rollout as rollout_lib
  from tpo_jax import search as search_lib

  c = _replay_config()
  env, init_fn, step_fn = _programs(c, ("tpo",))
  nets = train_step.make_networks(c, env)
  state, metrics = step_fn(init_fn(jax.random.PRNGKey(0)), jnp.asarray(True))
  assert np.isfinite(float(metrics["tpo/ppo_surrogate"]))

  # The second iteration by hand: its rollout goes to slot 1, slot 0 is replayed.
  from tpo_jax import losses
  from tpo_jax import normalizer as normalizer_lib

  search_fn = search_lib.make_search_fn(env, nets, c.search)

  @jax.jit
  def by_hand(state):  # one program (op by op, the checks below take seconds)
    tr = rollout_lib.rollout(
      env,
      train_step.search_actor(c, nets, search_fn, state),
      lambda obs: nets.value(state.params, obs),
      state.obs_stats,
      state.env_state,
      state.episodes,
      jax.random.PRNGKey(1),
      c.unroll_length,
    )[2]
    replay = state.replay.push(tr)
    stats = (state.params, state.obs_stats, state.reward_stats, replay)
    data = train_step.tpo_data(c, nets, *stats, tr)
    without = train_step.tpo_data(c, nets, *stats)
    mean, std = nets.policy(state.params, tr.obs)
    log_prob = networks_lib.gaussian_log_prob(mean, std, tr.action)
    # The term's advantages are GAE at tpo_ppo_gae_lambda (1 by default: the real discounted
    # return less v(s)); the value targets keep the phase's gae_lambda.
    rewards = train_step._scaled_rewards(c, state.reward_stats, replay.reward[1])
    nv = nets.value(state.params, normalizer_lib.normalize(state.obs_stats, replay.next_obs[1]))
    args = (rewards, data.value[1], nv, replay.terminated[1], replay.done[1], c.discount)
    gae_1, gae_phase = losses.gae(*args, 1.0)[0], losses.gae(*args, c.gae_lambda)[1]
    return tr, data, without, log_prob, gae_1, gae_phase

  tr, data, without, log_prob, gae_1, gae_phase = by_hand(state)
  np.testing.assert_array_equal(data.ppo_weight[1], 1.0)
  np.testing.assert_array_equal(data.ppo_weight[0], 0.0)
  np.testing.assert_array_equal(data.action[1], tr.action)
  np.testing.assert_allclose(data.log_prob[1], log_prob, rtol=1e-5)
  np.testing.assert_array_equal(without.ppo_weight, 0.0)
  np.testing.assert_allclose(data.advantage[1], gae_1, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(data.target[1], gae_phase, rtol=1e-5)
  assert c.tpo_ppo_gae_lambda == 1.0 and c.gae_lambda != 1.0


def test_unscored_envs_finish_episodes_without_entering_train_return():
  """rollout's `scored` mask: a finished episode of an unscored env resets its running return
  and is not recorded; the scored envs' are, in order."""
  from tpo_jax import rollout as rollout_lib

  stats = rollout_lib.init_episode_stats(3)
  done = jnp.zeros(3)
  scored = jnp.array([False, True, True])
  stats = rollout_lib._record_episodes(stats, jnp.array([1.0, 2.0, 3.0]), done, scored)
  stats = rollout_lib._record_episodes(stats, jnp.array([10.0, 20.0, 0.5]), jnp.ones(3), scored)
  np.testing.assert_array_equal(stats.running_return, 0.0)  # every episode ended
  assert int(stats.num_finished) == 2
  np.testing.assert_array_equal(stats.recent_returns[:3], [22.0, 3.5, 0.0])
  metrics = rollout_lib.episode_metrics(stats)
  assert float(metrics["train/return"]) == pytest.approx((22.0 + 3.5) / 2)
  everyone = rollout_lib._record_episodes(
    rollout_lib.init_episode_stats(3), jnp.ones(3), jnp.ones(3)
  )
  assert int(everyone.num_finished) == 3


def test_mean_played_envs_play_the_policy_mean_and_keep_the_search_targets():
  """mean_play_fraction: the first floor(f * B) envs play the policy's mean; every env keeps
  the same search's targets (the same key and tree), and the others play the search's pick.
  Their episodes are left out of train/return."""
  from tpo_jax import normalizer
  from tpo_jax import rollout as rollout_lib
  from tpo_jax import search as search_lib

  c = _tpo_config(total_steps=16 * 16 * 2, mean_play_fraction=0.3)  # 16 envs: the first 4
  assert np.asarray(train_step.mean_played(c, 16)).tolist() == [True] * 4 + [False] * 12
  # The state of the other TPO tests' program: init_fn reads neither mean_play_fraction nor phases.
  env, init_fn, _ = _programs(_tpo_config(), ("ppo", "tpo"))
  nets = train_step.make_networks(c, env)
  state = init_fn(jax.random.PRNGKey(0))
  search_fn = search_lib.make_search_fn(env, nets, c.search)
  obs = state.env_state.obs
  key = jax.random.PRNGKey(3)
  plain_c = dataclasses.replace(c, mean_play_fraction=0.0)
  # A rollout long enough to finish episodes records only the 12 search-played envs' episodes.
  c_long = dataclasses.replace(c, unroll_length=c.episode_length + 1)

  @jax.jit
  def everything(state):  # one program: both actors, the policy's mean and the long rollout
    mixed = train_step.search_actor(c, nets, search_fn, state)
    plain = train_step.search_actor(plain_c, nets, search_fn, state)
    nobs = normalizer.normalize(state.obs_stats, obs)
    episodes = rollout_lib.rollout(
      env,
      train_step.search_actor(c_long, nets, search_fn, state),
      lambda o: nets.value(state.params, o),
      state.obs_stats,
      state.env_state,
      state.episodes,
      key,
      c_long.unroll_length,
      ~train_step.mean_played(c_long, 16),
    )[1]
    return (
      mixed(key, nobs, state.env_state),
      plain(key, nobs, state.env_state),
      nets.policy(state.params, nobs)[0],
      episodes,
    )

  (a_mixed, x_mixed), (a_plain, x_plain), mean, episodes = everything(state)
  np.testing.assert_allclose(a_mixed[:4], mean[:4], rtol=1e-6)
  np.testing.assert_array_equal(a_mixed[4:], a_plain[4:])
  assert not np.allclose(a_plain[:4], mean[:4])
  for name in ("mu", "sigma", "root_value"):
    np.testing.assert_array_equal(x_mixed[name], x_plain[name], err_msg=name)
  assert int(episodes.num_finished) == 12


def test_mean_play_fraction_must_leave_the_search_some_envs():
  with pytest.raises(config_lib.ConfigError, match="mean_play_fraction"):
    _tpo_config(mean_play_fraction=1.0)


def test_annealed_learning_rate_scales_each_step_and_is_off_by_default():
  """anneal_learning_rate: iteration i's Adam steps are (1 - i / N) of the constant schedule's
  from the same state (Adam's moments do not depend on the step size); off, bit for bit the
  constant one."""
  c = _point_config(total_steps=16 * 16 * 4)
  annealed = dataclasses.replace(c, anneal_learning_rate=True)
  env, init_fn, _ = _programs(c)
  state = init_fn(jax.random.PRNGKey(0))
  state = state.replace(iteration=jnp.asarray(3, jnp.int32))  # the last of N = 4: factor 1/4
  assert train_step.step_scale(c, state.iteration) is None
  assert float(train_step.step_scale(annealed, state.iteration)) == 0.25
  # One epoch of one minibatch: the update is exactly the scale times Adam's.
  one = dataclasses.replace(annealed, num_epochs=1, minibatch_size=16 * 16)
  plain = dataclasses.replace(one, anneal_learning_rate=False)
  moved = {}
  for x in (one, plain):
    new, _ = _programs(x)[2](state, jnp.asarray(False))
    moved[x.anneal_learning_rate] = jax.tree.map(lambda a, b: a - b, new.params, state.params)
  for a, b in zip(jax.tree.leaves(moved[True]), jax.tree.leaves(moved[False]), strict=True):
    np.testing.assert_allclose(a, 0.25 * b, atol=1e-7)  # float32 params minus params


def test_tpo_num_epochs_sets_the_tpo_phase_passes_only():
  """tpo_num_epochs = E: a TPO iteration takes E x (T / minibatch) Adam steps (without a replay);
  0 is num_epochs, bit for bit; the PPO phase keeps num_epochs."""
  import optax

  # T = 256, minibatch 64: 4 steps per epoch. The paper-literal reading keeps no replay (M = 0):
  # with tpo_num_epochs 0, the program of test_tpo_improves_on_the_ppo_checkpoint_it_starts_from.
  assert PAPER_LITERAL["replay_iterations"] == 0
  c = _tpo_config(total_steps=16 * 16 * 4, **PAPER_LITERAL)
  state = _programs(c, ("ppo", "tpo"))[1](jax.random.PRNGKey(0))
  counts, params = {}, {}
  for epochs in (0, c.num_epochs, 2 * c.num_epochs):
    x = dataclasses.replace(c, tpo_num_epochs=epochs)
    step = _programs(x, ("ppo", "tpo"))[2]
    for phase in (False, True):
      new, _ = step(state, jnp.asarray(phase))
      counts[epochs, phase] = int(optax.tree_utils.tree_get(new.opt_state, "count"))
      params[epochs, phase] = new.params
  assert counts[0, True] == counts[c.num_epochs, True] == c.num_epochs * 4
  assert counts[2 * c.num_epochs, True] == 2 * c.num_epochs * 4
  assert {counts[e, False] for e in (0, c.num_epochs, 2 * c.num_epochs)} == {c.num_epochs * 4}
  chex.assert_trees_all_equal(params[0, True], params[c.num_epochs, True])
  chex.assert_trees_all_equal(params[0, False], params[2 * c.num_epochs, False])
