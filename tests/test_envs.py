"""Env registry, the tiny env's known optimum, the small MJX tasks' Gym semantics, and MJX smoke
tests of every registered task."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpo_jax import envs


def test_unknown_env_lists_valid_names():
  with pytest.raises(
    ValueError, match="unknown env 'Ant-v2'; valid envs: ant, cartpole_swingup, halfcheetah"
  ):
    envs.load("Ant-v2")


def test_point_env_known_optimum_and_time_limit():
  env = envs.load("point", episode_length=3)
  state = env.reset(jax.random.PRNGKey(0))
  # Best action from p: -p/dt clipped; reward -|p + dt a|^2 / A is then maximal.
  best = env.best_action(state.obs)
  r_best = env.step(state, best).reward
  for a in (jnp.zeros(2), -best, best * 0.5, jnp.ones(2)):
    assert float(env.step(state, a).reward) <= float(r_best) + 1e-7
  # The time limit truncates (and does not terminate) on the 3rd step.
  s = state
  flags = []
  for _ in range(3):
    s = env.step(s, jnp.zeros(2))
    flags.append((float(s.terminated), float(s.truncated)))
  assert flags == [(0.0, 0.0), (0.0, 0.0), (0.0, 1.0)]


def test_point_env_terminates_outside_the_box():
  env = envs.load("point")
  s = env.reset(jax.random.PRNGKey(1))
  for _ in range(12):  # 12 * 0.25 = 3 > 2 + 1
    s = env.step(s, jnp.ones(2))
  assert float(s.terminated) == 1.0 and float(s.truncated) == 0.0


def test_actions_are_clipped_and_scaled():
  env = envs.PointEnv()
  np.testing.assert_allclose(env.scale_action(jnp.array([5.0, -0.5])), [1.0, -0.5])


@pytest.mark.parametrize("name", sorted(envs.PAPER_SIZES))
def test_every_mjx_env_has_the_papers_action_space(name):
  """Loading builds the MJX model and traces reset (no compile): a few seconds per task."""
  env = envs.load(name)
  low, high = envs.PAPER_SIZES[name][1], envs.PAPER_SIZES[name][2]
  assert env.action_size == low
  np.testing.assert_allclose(env.ctrl_high, high, rtol=1e-6)
  assert env.observation_size > 0


def test_the_paper_tasks_and_the_small_mjx_tasks_are_all_registered():
  assert set(envs.PAPER_SIZES) < set(envs.MJX_ENVS)
  small = {"cartpole_swingup", "inverted_double_pendulum", "reacher"}
  assert set(envs.MJX_ENVS) - set(envs.PAPER_SIZES) == small


@pytest.mark.parametrize(
  "name, sizes, xml_solver",
  [("inverted_double_pendulum", (8, 1, 1000), (100, 50)), ("reacher", (11, 2, 50), (100, 50))],
)
def test_small_mjx_tasks_sizes_time_limits_and_solver(name, sizes, xml_solver):
  """Gym's time limits (IDP 1000, Reacher 50) from the registry and from the config; ctrl ±1;
  the config's cheaper solver 2 / 5 (ENV_DIFFS) reaches the model, the XML's is one flag away.
  No compile: loading traces reset only."""
  from tpo_jax import config as config_lib

  env = envs.load(name)
  assert (env.observation_size, env.action_size, env.episode_length) == sizes
  np.testing.assert_allclose(env.ctrl_low, -1.0)
  np.testing.assert_allclose(env.ctrl_high, 1.0)
  assert envs.solver_of(env) == xml_solver  # the XMLs leave MuJoCo's defaults
  c = config_lib.make(name)
  assert c.episode_length == sizes[2]
  assert (c.solver_iterations, c.solver_ls_iterations) == (2, 5)
  assert envs.solver_of(envs.for_config(c)) == (2, 5)
  xml = config_lib.make(name, overrides={"solver_iterations": 0, "solver_ls_iterations": 0})
  assert envs.solver_of(envs.for_config(xml)) == xml_solver


@pytest.mark.mjx
def test_inverted_double_pendulum_falls_and_terminates():
  """Gym's IDP: about 9.3 per upright step (10 alive bonus - (y_tip - 2)^2 with y_tip <= 1.2);
  pushing the cart one way topples the poles, and the tip below 1 is a termination (not a time
  limit) whose step loses the alive bonus."""
  env = envs.load("inverted_double_pendulum", None, (2, 5))
  step = jax.jit(env.step)
  s = step(jax.jit(env.reset)(jax.random.PRNGKey(0)), jnp.zeros(1))
  assert 9.2 < float(s.reward) <= 9.36 and float(s.done) == 0.0
  for _ in range(60):
    s = step(s, jnp.ones(1))
    if float(s.done):
      break
  assert (float(s.terminated), float(s.truncated)) == (1.0, 0.0) and int(s.time) < 60
  assert float(s.reward) < 0.0 and np.all(np.isfinite(s.obs))


@pytest.mark.mjx
def test_reacher_reward_is_the_tips_distance_and_control_cost():
  """Gym's Reacher: r = -|tip - target| - |a|^2 (obs[-3:] is tip - target), no termination, and
  the 50-step time limit truncates."""
  env = envs.load("reacher", None, (2, 5))
  step = jax.jit(env.step)
  s = jax.jit(env.reset)(jax.random.PRNGKey(0))
  a = jnp.array([0.5, -0.25])
  for _ in range(49):
    s = step(s, a)
    expected = -float(jnp.linalg.norm(s.obs[-3:])) - 0.3125
    np.testing.assert_allclose(float(s.reward), expected, rtol=1e-5, atol=1e-6)
    assert float(s.done) == 0.0
  s = step(s, a)
  assert (float(s.terminated), float(s.truncated), int(s.time)) == (0.0, 1.0, 50)


def test_control_suite_tolerance_known_values():
  """The Control Suite's shaped terms: 1 at the target, 0.1 at the margin (gaussian), 1 - d^2
  inside the margin and 0 beyond it (quadratic)."""
  tol = envs._tolerance
  x = jnp.array([0.0, 2.0, -2.0, 4.0])
  np.testing.assert_allclose(tol(x, 2.0), [1.0, 0.1, 0.1, 0.1**4], rtol=1e-5)
  x = jnp.array([0.0, 0.5, -1.0, 1.5])
  np.testing.assert_allclose(tol(x, 1.0, "quadratic"), [1.0, 0.75, 0.0, 0.0], atol=1e-7)


@pytest.mark.mjx
def test_cartpole_swingup_starts_hanging_scores_one_upright_and_truncates():
  """The pole starts hanging (reward about 0); held upright at rest it scores the maximum, 1 a
  step; 200 steps of 0.05 s end in a time limit, never a termination. The XML's solver 1 / 4 is
  the config's (no ENV_DIFFS solver)."""
  from tpo_jax import config as config_lib

  env = envs.for_config(config_lib.make("cartpole_swingup"))
  assert (env.observation_size, env.action_size, env.episode_length) == (5, 1, 200)
  assert envs.solver_of(env) == (1, 4) and abs(float(env.dt) - 0.05) < 1e-6
  step = jax.jit(env.step)
  s = jax.jit(env.reset)(jax.random.PRNGKey(0))
  np.testing.assert_allclose(s.obs[1], -1.0, atol=1e-3)  # cos(theta): hanging down
  s = step(s, jnp.zeros(1))
  assert 0.0 <= float(s.reward) < 1e-3
  upright = jax.jit(env._env.pipeline_init)(jnp.zeros(2), jnp.zeros(2))  # eager MJX: ~20 s
  up = s.replace(core=s.core.replace(pipeline_state=upright))
  assert float(step(up, jnp.zeros(1)).reward) > 0.999
  assert float(step(up, jnp.ones(1)).reward) < 0.81  # small control: (4 + 0) / 5 at |u| = 1
  for _ in range(199):
    s = step(s, jnp.zeros(1))
  assert (float(s.terminated), float(s.truncated), int(s.time)) == (0.0, 1.0, 200)


# Stepping compiles MJX (15-40 s per task on CPU): the default run steps the task we build
# ourselves (swimmer), test_evaluate.py plays hopper episodes and the tests above step cartpole,
# reacher and the double pendulum; `make test-all` steps every task here, ant (42 s) included.
_STEPPED_BY_DEFAULT = ("swimmer",)


@pytest.mark.mjx
@pytest.mark.parametrize(
  "name",
  [
    name if name in _STEPPED_BY_DEFAULT else pytest.param(name, marks=pytest.mark.slow)
    for name in envs.MJX_ENVS
  ],
)
def test_mjx_env_resets_and_steps_under_jit(name):
  env = envs.load(name)
  b = 2
  keys = jax.random.split(jax.random.PRNGKey(0), b)

  # Reset and step are jitted apart, so each is compiled once (MJX compiles dominate on CPU).
  step = jax.jit(jax.vmap(env.step))
  s = jax.jit(jax.vmap(env.reset))(keys)
  a = jax.random.uniform(keys[0], (b, env.action_size), minval=-1, maxval=1)
  s = step(step(s, a), -a)
  assert s.obs.shape == (b, env.observation_size)
  assert np.all(np.isfinite(s.obs)) and np.all(np.isfinite(s.reward))
  np.testing.assert_array_equal(s.time, [2, 2])


def test_pendulum_matches_the_gym_task():
  """Pendulum-v1: torque ±2 from the [-1, 1] box, 200-step time limit, no termination, and the
  reward -(θ² + 0.1 θ̇² + 0.001 u²) of the state before the step."""
  env = envs.load("pendulum")
  assert (env.observation_size, env.action_size, env.episode_length) == (3, 1, 200)
  np.testing.assert_allclose(env.scale_action(jnp.array([0.5])), [1.0])
  s = env.reset(jax.random.PRNGKey(0))
  theta = float(jnp.arctan2(s.obs[1], s.obs[0]))
  expected = -(theta**2 + 0.1 * float(s.obs[2]) ** 2 + 0.001 * 2.0**2)
  s1 = env.step(s, jnp.array([1.0]))
  np.testing.assert_allclose(float(s1.reward), expected, rtol=1e-5)
  step = jax.jit(env.step)
  for _ in range(199):
    s1 = step(s1, jnp.array([0.3]))
  assert (float(s1.terminated), float(s1.truncated), int(s1.time)) == (0.0, 1.0, 200)


def test_mountaincar_reaching_the_goal_terminates():
  """MountainCarContinuous-v0: +100 and termination at the flag; the time limit (999) truncates."""
  env = envs.load("mountaincar")
  assert (env.observation_size, env.action_size, env.episode_length) == (2, 1, 999)
  step = jax.jit(env.step)
  s = env.reset(jax.random.PRNGKey(0))
  # Bang-bang in the direction of the velocity pumps energy in and reaches the goal.
  for _ in range(300):
    s = step(s, jnp.where(s.obs[1:] >= 0, 1.0, -1.0))
    if float(s.done):
      break
  assert float(s.terminated) == 1.0 and float(s.truncated) == 0.0
  assert float(s.reward) > 99.0 and float(s.obs[0]) >= 0.45


def test_the_solver_settings_reach_the_mjx_model():
  """config -> envs.for_config -> the model's static solver options (no compile)."""
  from tpo_jax import config as config_lib

  hopper = config_lib.make("hopper")
  assert (hopper.solver_iterations, hopper.solver_ls_iterations) == (1, 4)  # ENV_DIFFS
  assert envs.solver_of(envs.for_config(hopper)) == (1, 4)
  xml = config_lib.make("hopper", overrides={"solver_iterations": 0, "solver_ls_iterations": 0})
  assert envs.solver_of(envs.for_config(xml)) == (4, 50)  # brax's hopper.xml
  assert envs.solver_of(envs.load("hopper", None, (2, 0))) == (2, 50)  # 0 keeps the XML's
  assert envs.solver_of(envs.load("point")) is None
  assert envs.solver_of(envs.load("pendulum", None, (1, 4))) is None  # no solver: ignored


def test_importing_the_package_sets_the_cpu_scheduler_flag():
  """XLA:CPU's concurrency-optimized scheduler deadlocked vmapped seeds of hopper at solver 1 /
  ls 4 (tpo_jax/__init__.py); the flag must be in XLA_FLAGS before the CPU backend starts."""
  import os

  import tpo_jax  # noqa: F401

  assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in os.environ["XLA_FLAGS"]


@pytest.mark.mjx
def test_two_vmapped_hopper_seeds_initialise_at_solver_1():
  """The deadlock's own case, in a child process so that a regression fails instead of hanging:
  train_step's init of 2 vmapped seeds on hopper at solver 1 / ls 4 (never returned without the
  scheduler flag; about 15 s with it)."""
  import subprocess
  import sys

  code = (
    "import jax\n"
    "from tpo_jax import config, envs, train_step\n"
    "c = config.make('hopper', overrides=dict(num_seeds=2, num_envs=8, unroll_length=4,"
    " minibatch_size=16))\n"
    "init, _ = train_step.make_train_step(c, envs.for_config(c), ('ppo',))\n"
    "s = jax.jit(jax.vmap(init))(jax.random.split(jax.random.PRNGKey(0), 2))\n"
    "print(int(jax.device_get(s.iteration).sum()))\n"
  )
  done = subprocess.run(
    [sys.executable, "-c", code], capture_output=True, text=True, timeout=240, check=False
  )
  assert done.returncode == 0, done.stderr[-2000:]
  assert done.stdout.strip().endswith("0")
