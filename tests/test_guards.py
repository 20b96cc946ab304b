"""Regression guards: a few TPO iterations from a saved PPO checkpoint (tests/data/<task>_ppo,
tests/make_guard_checkpoint.py) must keep the policy's std and must not lower the deterministic
policy's return. CPU-sized tasks of each kind: pendulum (gymnax), reacher and the cartpole swing-up
(MJX). `make test` runs the pendulum and cartpole guards (the cartpole guard's setup took 76 s
of a fresh clone's suite on 2 cores, 2026-12-21, most of it compiling the TPO step at full
optimisation); `make test-all` the reacher's as well. The pendulum figures below were re-measured
with the jitted measurement and at the suite's cheap compile settings (unchanged)."""

import json
import os

import jax
import jax.numpy as jnp
import pytest
from fast_compile import FULL

from tpo_jax import config as config_lib
from tpo_jax import envs, train_step

# The paper-literal targets: sigma_TS the visits' spread, raw Q, no reward normalisation.
PAPER_LITERAL = json.load(
  open(
    os.path.join(os.path.dirname(__file__), "..", "experiments", "configs", "paper_literal.json")
  )
)


def _measure_fn(c, env, probe):
  """(params, obs_stats) -> (mean policy std on the probe observations [N, O], raw, and the
  deterministic return on 64 evaluation episodes), compiled once for before and after."""
  from tpo_jax import normalizer, rollout

  nets = train_step.make_networks(c, env)

  @jax.jit
  def measure(params, obs_stats):
    std = nets.policy(params, normalizer.normalize(obs_stats, probe))[1]
    act = lambda k, o, s: (nets.policy(params, o)[0], {})
    ret = rollout.evaluate(env, act, obs_stats, jax.random.PRNGKey(99), 64)["eval/return"]
    return jnp.mean(std), ret

  return lambda state: tuple(float(x) for x in measure(state.params, state.obs_stats))


TPO_GUARD_ITERATIONS = 8
MJX_GUARDS = ("reacher", "cartpole_swingup")


def tpo_from_saved_checkpoint(task="pendulum", iterations=TPO_GUARD_ITERATIONS, **overrides):
  """(std, eval return) of the policy at the task's saved PPO checkpoint (tests/data/<task>_ppo)
  and after a few TPO iterations."""
  import make_guard_checkpoint as fixture

  from tpo_jax import train as train_cli

  c = config_lib.make(task, overrides={**fixture.OVERRIDES, **overrides})
  env = envs.for_config(c)
  init_fn, step_fn = train_step.make_train_step(c, env, ("tpo",))
  target = jax.eval_shape(init_fn, jax.random.PRNGKey(1))  # shapes only: the init is not compiled
  source = os.path.join(fixture.path(task), "checkpoints")
  state = train_cli.restore_state(c, target, source, train_cli._expected_meta(c, env))
  # The std is measured on the checkpoint's own observations, the states its envs were in.
  measure = _measure_fn(c, env, state.env_state.obs)
  before = measure(state)
  # MJX's TPO iterations run long enough for full optimisation to pay (tests/fast_compile.py).
  step_fn = jax.jit(step_fn, compiler_options=FULL if c.env in MJX_GUARDS else None)
  for _ in range(iterations):
    state, _ = step_fn(state, jnp.asarray(True))
  return before, measure(state)


@pytest.fixture(scope="module")
def pendulum_guard():
  return tpo_from_saved_checkpoint("pendulum")


def test_tpo_from_a_saved_pendulum_checkpoint_keeps_its_std(pendulum_guard):
  """Regression guard for the sigma collapse: a few TPO iterations from a saved PPO checkpoint
  must keep the policy's std above half its value at the switch. Measured: 0.56 -> 0.56 with the
  defaults (0.58 with the defaults before 2026-12-20: M = 0, sigma_TS the policy's std); the
  paper-literal reading collapses it (next test)."""
  (std_before, _), (std_after, _) = pendulum_guard
  assert std_after > 0.5 * std_before, (std_before, std_after)


def test_tpo_from_a_saved_pendulum_checkpoint_keeps_its_deterministic_return(pendulum_guard):
  """...and the policy mean must not end below the PPO policy it started from. Measured: -192.6
  -> -168.4 (before 2026-12-20's defaults: -170.5; 8 more PPO iterations from the same
  checkpoint: -177.4)."""
  (_, ret_before), (_, ret_after) = pendulum_guard
  assert ret_after >= ret_before, (ret_before, ret_after)


def test_the_guard_catches_the_paper_literal_collapse():
  """The guard can fail: with sigma_TS the visits' spread, raw Q, no reward normalisation and
  no replay (`experiments/configs/paper_literal.json`) the std falls 0.56 -> 0.17 and the
  deterministic return to -204.7 in the same 8 iterations."""
  (std_before, _), (std_after, _) = tpo_from_saved_checkpoint("pendulum", **PAPER_LITERAL)
  assert std_after < 0.5 * std_before, (std_before, std_after)


@pytest.fixture(scope="module")
def reacher_guard():  # `make test-all` only: the cartpole guard below checks the same on MJX
  return tpo_from_saved_checkpoint("reacher")


@pytest.mark.slow
def test_tpo_from_a_saved_reacher_checkpoint_keeps_std_and_deterministic_return(reacher_guard):
  """The same guard on an MJX task: brax's reacher at solver 2 / 5, its checkpoint seed 0 of the
  suite's run at the switch (50 PPO iterations, deterministic return about -7.3). Measured on
  CPU (2026-12-20): 8 default TPO iterations -7.26 -> -6.57, std 0.193 -> 0.189 (the defaults
  before 2026-12-20: -6.96, std 0.20); 8 more PPO iterations from the same checkpoint -7.16."""
  (std_before, ret_before), (std_after, ret_after) = reacher_guard
  assert std_after > 0.5 * std_before, (std_before, std_after)
  assert ret_after >= ret_before, (ret_before, ret_after)


@pytest.fixture(scope="module")
def cartpole_guard():
  return tpo_from_saved_checkpoint("cartpole_swingup")


def test_tpo_from_a_saved_cartpole_checkpoint_keeps_std_and_deterministic_return(cartpole_guard):
  """The same guard on the Control Suite's cartpole swing-up (MJX, solver 1 / 4, 200-step
  episodes), its checkpoint seed 0 of the suite's run at the switch (50 PPO iterations).
  Measured on CPU (2026-12-20): 8 default TPO iterations 97.7 -> 127.4, std 0.41 -> 0.39 (the
  defaults before 2026-12-20: 120.1, std 0.40); 8 more PPO iterations from the same checkpoint
  102.5."""
  (std_before, ret_before), (std_after, ret_after) = cartpole_guard
  assert std_after > 0.5 * std_before, (std_before, std_after)
  assert ret_after >= ret_before, (ret_before, ret_after)
