"""Environment registry: the paper's six MJX locomotion tasks, three small MJX tasks and the gymnax
tasks of the CPU proving ground, and a tiny pure-JAX task for tests.

Every env exposes the same small, pure interface, for one (unbatched) environment:

    state = env.reset(key)            # EnvState
    state = env.step(state, action)   # EnvState, no auto-reset

`step` counts time and raises `truncated` at `episode_length`; physics failure (a fallen robot)
raises `terminated`. The two are kept apart so that GAE and the tree search bootstrap through a
time limit but not through a termination. Auto-reset is the caller's job (see `rollout.py`), since
the tree search must be able to step any stored state, including one that ends an episode.

Actions are in the normalised box [-1, 1]^A; `step` clips them and scales them into the actuator's
control range (Humanoid's is ±0.4), so policies and the search never see env-specific bounds.

Letters: O observation size, A action size.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EnvState:
  """State of one environment. Batched states carry a leading [B] (or [B, K]) on every leaf."""

  core: Any  # env-specific pytree (a brax `State` for the MJX tasks)
  obs: jax.Array  # [O] observation after the last step
  reward: jax.Array  # [] reward of the last step
  terminated: jax.Array  # [] 1.0 if the last step ended the episode by failure
  truncated: jax.Array  # [] 1.0 if the last step hit the time limit (and did not terminate)
  time: jax.Array  # [] int32, steps taken since reset

  @property
  def done(self) -> jax.Array:
    return jnp.maximum(self.terminated, self.truncated)


class Env:
  """Base class. Subclasses implement `_reset` and `_step` on their own `core` pytree."""

  name: str = ""
  observation_size: int
  action_size: int
  episode_length: int = 1000

  def __init__(self, ctrl_low: jax.Array, ctrl_high: jax.Array):
    self.ctrl_low = jnp.asarray(ctrl_low, jnp.float32)  # [A]
    self.ctrl_high = jnp.asarray(ctrl_high, jnp.float32)  # [A]

  # -- to implement ---------------------------------------------------------------------------
  def _reset(self, key: jax.Array) -> tuple[Any, jax.Array]:
    """Returns (core, obs [O])."""
    raise NotImplementedError

  def _step(self, core: Any, ctrl: jax.Array) -> tuple[Any, jax.Array, jax.Array, jax.Array]:
    """Returns (core, obs [O], reward [], terminated [])."""
    raise NotImplementedError

  # -- public -------------------------------------------------------------------------------
  def reset(self, key: jax.Array) -> EnvState:
    core, obs = self._reset(key)
    zero = jnp.zeros((), jnp.float32)
    return EnvState(core, obs, zero, zero, zero, jnp.zeros((), jnp.int32))

  def step(self, state: EnvState, action: jax.Array) -> EnvState:
    """One env step from `state` with a normalised action in [-1, 1]^A."""
    ctrl = self.scale_action(action)
    core, obs, reward, terminated = self._step(state.core, ctrl)
    time = state.time + 1
    terminated = terminated.astype(jnp.float32)
    truncated = (time >= self.episode_length).astype(jnp.float32) * (1.0 - terminated)
    return EnvState(core, obs, reward.astype(jnp.float32), terminated, truncated, time)

  def scale_action(self, action: jax.Array) -> jax.Array:
    """Maps [-1, 1]^A onto [ctrl_low, ctrl_high]; values outside the box are clipped."""
    unit = (jnp.clip(action, -1.0, 1.0) + 1.0) / 2.0
    return self.ctrl_low + unit * (self.ctrl_high - self.ctrl_low)


# ------------------------------------------------------------------------------------------------
# Tiny pure-JAX env with a known optimum.


class PointEnv(Env):
  """A point in R^A pulled to the origin: the optimum is known in closed form.

  p_0 ~ U[-1, 1]^A, p_{t+1} = p_t + dt * a_t, r_t = -|p_{t+1}|^2 / A.
  The greedy (and optimal) action is a* = clip(-p / dt, -1, 1); once at the origin the best
  reward is 0 per step. The episode terminates if any coordinate leaves [-2, 2], which a good
  policy never does, so termination handling is still exercised by bad ones.
  """

  name = "point"

  def __init__(self, action_size: int = 2, episode_length: int = 50, dt: float = 0.25):
    self.observation_size = action_size
    self.action_size = action_size
    self.episode_length = episode_length
    self.dt = dt
    super().__init__(-jnp.ones(action_size), jnp.ones(action_size))

  def _reset(self, key):
    p = jax.random.uniform(key, (self.action_size,), minval=-1.0, maxval=1.0)
    return p, p

  def _step(self, core, ctrl):
    p = core + self.dt * ctrl
    reward = -jnp.sum(jnp.square(p)) / self.action_size
    terminated = jnp.any(jnp.abs(p) > 2.0)
    return p, p, reward, terminated

  def best_action(self, obs: jax.Array) -> jax.Array:
    """The closed-form optimal action for observation `obs` (= position)."""
    return jnp.clip(-obs / self.dt, -1.0, 1.0)


# ------------------------------------------------------------------------------------------------
# gymnax's classic continuous-control tasks: the CPU-sized proving ground (docs/fidelity.md).


class GymnaxEnv(Env):
  """A gymnax task behind the `Env` interface, stepped with `step_env` (no auto-reset).

  gymnax's `done` mixes the time limit into termination; here termination is the task's own
  `is_terminated` (MountainCar's goal; Pendulum has none) and the time limit is ours
  (`episode_length`, gymnax's `max_steps_in_episode` by default), raised as `truncated`.
  Actions in [-1, 1] are mapped onto the task's bounds (Pendulum's torque is ±2).
  """

  def __init__(self, name: str, gymnax_id: str, episode_length: int | None = None):
    import gymnax  # imported on first use: it pulls in gymnasium, matplotlib and seaborn

    self.name = name
    self._env, self._params = gymnax.make(gymnax_id)
    space = self._env.action_space(self._params)
    self.observation_size = int(self._env.observation_space(self._params).shape[0])
    self.action_size = int(space.shape[0]) if space.shape else 1
    self.episode_length = episode_length or int(self._params.max_steps_in_episode)
    low = jnp.broadcast_to(jnp.asarray(space.low, jnp.float32), (self.action_size,))
    high = jnp.broadcast_to(jnp.asarray(space.high, jnp.float32), (self.action_size,))
    super().__init__(low, high)

  def _reset(self, key):
    obs, core = self._env.reset_env(key, self._params)
    return _strongly_typed(core), obs.astype(jnp.float32)

  def _step(self, core, ctrl):
    # Both tasks are deterministic: step_env ignores its key.
    obs, core, reward, _, _ = self._env.step_env(jax.random.PRNGKey(0), core, ctrl, self._params)
    terminated = self._env.is_terminated(core, self._params)
    core = _strongly_typed(core)
    return core, obs.astype(jnp.float32), jnp.reshape(reward, ()), jnp.reshape(terminated, ())


def _strongly_typed(tree):
  """gymnax builds some state leaves from Python scalars (weakly typed); a state whose types
  change after one step would make every jitted train step compile twice."""
  return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), tree)


# ------------------------------------------------------------------------------------------------
# MJX tasks.


class BraxEnv(Env):
  """One of brax's locomotion envs on the `mjx` backend, behind the `Env` interface.

  The brax `State` is kept whole as `core`, so brax's own reward and termination logic runs
  unchanged; brax's `done` is termination only (we add the time limit ourselves).
  """

  def __init__(
    self,
    name: str,
    brax_env: Any,
    episode_length: int = 1000,
    solver: tuple[int, int] | None = None,
  ):
    self.name = name
    if solver is not None:
      set_solver(brax_env, *solver)
    self._env = brax_env
    # brax's `observation_size` runs a whole reset op by op (over a minute on CPU for most
    # tasks); its shape alone is the same, from tracing.
    obs = jax.eval_shape(brax_env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32)).obs
    self.observation_size = int(obs.shape[-1])
    self.action_size = int(brax_env.action_size)
    self.episode_length = episode_length
    ctrl_range = brax_env.sys.actuator_ctrlrange
    super().__init__(ctrl_range[:, 0], ctrl_range[:, 1])

  @property
  def sys(self):
    return self._env.sys

  @property
  def dt(self):
    return self._env.dt

  def _reset(self, key):
    s = self._env.reset(key)
    return s, s.obs

  def _step(self, core, ctrl):
    s = self._env.step(core, ctrl)
    return s, s.obs, s.reward, s.done


def set_solver(brax_env: Any, iterations: int, ls_iterations: int) -> None:
  """Sets the MJX constraint solver's iteration caps of `brax_env` in place, before any jit.

  MJX's `Option.iterations` / `ls_iterations` are static (Python ints in the model's treedef),
  so they change the compiled program: 1 iteration skips the solver's while loop altogether. 0
  keeps the env's own value (brax's XMLs: 4 / 50 for hopper, walker2d and halfcheetah).
  """
  opt = brax_env.sys.opt
  opt = opt.replace(
    iterations=int(iterations) or opt.iterations,
    ls_iterations=int(ls_iterations) or opt.ls_iterations,
  )
  brax_env.sys = brax_env.sys.replace(opt=opt)


def solver_of(env: Env) -> tuple[int, int] | None:
  """(iterations, ls_iterations) of an MJX env's solver; None for the pure-JAX tasks."""
  if not isinstance(env, BraxEnv):
    return None
  return int(env.sys.opt.iterations), int(env.sys.opt.ls_iterations)


def _make_mjx_swimmer():
  """Gym's Swimmer on MJX: brax ships `swimmer.xml` but only for its `generalized` backend.

  MJX supports the XML's fluid (density 4000, viscosity 0.1, MuJoCo's inertia model), so we build
  a brax `PipelineEnv` on it with backend `mjx`. Reward (as Gym v2): forward velocity of the
  front tip minus 1e-4 * |a|^2; observation qpos[2:] (3) and qvel (5); frame skip 4 (dt = 0.04);
  no termination.
  """
  from brax.envs.base import PipelineEnv, State
  from brax.io import mjcf
  from etils import epath

  class MjxSwimmer(PipelineEnv):
    def __init__(self, ctrl_cost_weight: float = 1e-4, reset_noise_scale: float = 0.1):
      sys = mjcf.load(epath.resource_path("brax") / "envs/assets/swimmer.xml")
      super().__init__(sys=sys, backend="mjx", n_frames=4)
      self._ctrl_cost_weight = ctrl_cost_weight
      self._noise_scale = reset_noise_scale

    def reset(self, rng):
      k1, k2 = jax.random.split(rng)
      s = self._noise_scale
      qpos = self.sys.init_q + jax.random.uniform(k1, (self.sys.q_size(),), minval=-s, maxval=s)
      qvel = jax.random.uniform(k2, (self.sys.qd_size(),), minval=-s, maxval=s)
      ps = self.pipeline_init(qpos, qvel)
      zero = jnp.zeros(())
      metrics = {"x_velocity": zero}
      return State(ps, self._obs(ps), zero, zero, metrics)

    def step(self, state, action):
      ps0 = state.pipeline_state
      ps = self.pipeline_step(ps0, action)
      x_velocity = (ps.q[0] - ps0.q[0]) / self.dt
      reward = x_velocity - self._ctrl_cost_weight * jnp.sum(jnp.square(action))
      metrics = {"x_velocity": x_velocity}
      return state.replace(pipeline_state=ps, obs=self._obs(ps), reward=reward, metrics=metrics)

    def _obs(self, ps):
      return jnp.concatenate([ps.q[2:], ps.qd])

  return MjxSwimmer()


def _tolerance(x: jax.Array, margin: float, sigmoid: str = "gaussian") -> jax.Array:
  """DeepMind Control's shaped reward term for a target at 0: 1 at x = 0, falling with |x| / margin
  to 0.1 at the margin (gaussian) or to 0 at it (quadratic, 0 beyond)."""
  d = jnp.abs(x) / margin
  if sigmoid == "gaussian":
    return jnp.exp(-0.5 * jnp.square(d) * (-2.0 * jnp.log(0.1)))
  return jnp.where(d < 1.0, 1.0 - jnp.square(d), 0.0)  # quadratic


def _make_mjx_cartpole_swingup(n_frames: int = 5):
  """DeepMind Control's cartpole swing-up on MJX (`assets/cartpole.xml`), a proving-ground task.

  The pole starts hanging down (angle pi + 0.01 N(0, 1), cart and velocities 0.01 N(0, 1)); the
  smooth reward, each term in [0, 1] as the Control Suite's, is
    upright (1 + cos theta) / 2  x  centered (1 + tol(x, 2)) / 2  x  small control (4 + tol_q(u, 1))
    / 5  x  small velocity (1 + tol(theta_dot, 5)) / 2,
  at most 1 a step. Observation (5): cart position, cos and sin of the pole's angle, cart and pole
  velocities. Physics at 0.01 s, `n_frames` = 5 physics steps per action (control at 0.05 s, as
  Pendulum-v1; the Control Suite acts every 0.01 s), no termination.
  """
  from brax.envs.base import PipelineEnv, State
  from brax.io import mjcf
  from etils import epath

  class MjxCartpoleSwingup(PipelineEnv):
    def __init__(self):
      sys = mjcf.load(epath.resource_path("tpo_jax") / "assets/cartpole.xml")
      super().__init__(sys=sys, backend="mjx", n_frames=n_frames)

    def reset(self, rng):
      k1, k2 = jax.random.split(rng)
      qpos = jnp.array([0.0, jnp.pi]) + 0.01 * jax.random.normal(k1, (2,))
      qvel = 0.01 * jax.random.normal(k2, (2,))
      ps = self.pipeline_init(qpos, qvel)
      zero = jnp.zeros(())
      return State(ps, self._obs(ps), zero, zero, {"upright": zero})

    def step(self, state, action):
      ps = self.pipeline_step(state.pipeline_state, action)
      upright = (1.0 + jnp.cos(ps.q[1])) / 2.0
      centered = (1.0 + _tolerance(ps.q[0], 2.0)) / 2.0
      small_control = (4.0 + _tolerance(action[0], 1.0, "quadratic")) / 5.0
      small_velocity = (1.0 + _tolerance(ps.qd[1], 5.0)) / 2.0
      reward = upright * centered * small_control * small_velocity
      obs = self._obs(ps)
      return state.replace(pipeline_state=ps, obs=obs, reward=reward, metrics={"upright": upright})

    def _obs(self, ps):
      q, qd = ps.q, ps.qd
      return jnp.stack([q[0], jnp.cos(q[1]), jnp.sin(q[1]), qd[0], qd[1]])

  return MjxCartpoleSwingup()


def _brax(name: str) -> Callable[[], Any]:
  def make():
    from brax import envs as brax_envs

    return brax_envs.get_environment(name, backend="mjx")

  return make


# name -> constructor of the inner brax env (built lazily: MJX model building takes seconds).
_MJX_TASKS: dict[str, Callable[[], Any]] = {
  "ant": _brax("ant"),
  # Not in the paper: DeepMind Control's cartpole swing-up (docs/fidelity.md, "New proving-ground
  # tasks"); 200 steps of 0.05 s, as the Control Suite's 10 s.
  "cartpole_swingup": _make_mjx_cartpole_swingup,
  "halfcheetah": _brax("halfcheetah"),
  "hopper": _brax("hopper"),
  "humanoid": _brax("humanoid"),
  # Not in the paper: small MJX tasks for the CPU proving ground (docs/fidelity.md, "New
  # proving-ground tasks"). Gym's InvertedDoublePendulum (obs 8: Gym's 3 constraint forces
  # left out; terminates when the tip falls below 1) and Reacher (obs 11; no termination).
  "inverted_double_pendulum": _brax("inverted_double_pendulum"),
  "reacher": _brax("reacher"),
  "swimmer": _make_mjx_swimmer,
  "walker2d": _brax("walker2d"),
}
# Time limits other than 1000 steps (Gym's): Reacher-v2's 50, the swing-up's 10 s.
_MJX_EPISODE_LENGTHS: dict[str, int] = {"reacher": 50, "cartpole_swingup": 200}
_TINY_TASKS: dict[str, Callable[..., Env]] = {"point": PointEnv}
# name -> gymnax id of the proving-ground tasks.
_GYMNAX_TASKS: dict[str, str] = {
  "mountaincar": "MountainCarContinuous-v0",
  "pendulum": "Pendulum-v1",
}

MJX_ENVS: tuple[str, ...] = tuple(sorted(_MJX_TASKS))
GYMNAX_ENVS: tuple[str, ...] = tuple(sorted(_GYMNAX_TASKS))
ALL_ENVS: tuple[str, ...] = MJX_ENVS + GYMNAX_ENVS + tuple(sorted(_TINY_TASKS))

# Table 1 of the paper (Gym v2 sizes), for the README's side-by-side table.
PAPER_SIZES: dict[str, tuple[int, int, float]] = {
  "ant": (111, 8, 1.0),
  "halfcheetah": (17, 6, 1.0),
  "hopper": (11, 3, 1.0),
  "humanoid": (376, 17, 0.4),
  "swimmer": (8, 2, 1.0),
  "walker2d": (17, 6, 1.0),
}


def check_name(name: str) -> None:
  """Raises a ValueError listing the valid names if `name` is not registered. Imports nothing."""
  if name not in ALL_ENVS:
    raise ValueError(f"unknown env {name!r}; valid envs: {', '.join(ALL_ENVS)}")


@functools.cache
def _load_cached(name: str, episode_length: int | None, solver: tuple[int, int] | None) -> Env:
  if name in _TINY_TASKS:
    kwargs = {} if episode_length is None else {"episode_length": episode_length}
    return _TINY_TASKS[name](**kwargs)
  if name in _GYMNAX_TASKS:
    return GymnaxEnv(name, _GYMNAX_TASKS[name], episode_length)
  episode_length = episode_length or _MJX_EPISODE_LENGTHS.get(name, 1000)
  return BraxEnv(name, _MJX_TASKS[name](), episode_length, solver)


def load(
  name: str, episode_length: int | None = None, solver: tuple[int, int] | None = None
) -> Env:
  """Builds (once per process and settings) the env registered as `name`.

  `solver`: (iterations, ls_iterations) of the MJX constraint solver, 0 keeping the env's own;
  ignored by the pure-JAX tasks, which have none.
  """
  check_name(name)
  if solver is not None and not any(solver):
    solver = None
  return _load_cached(name, episode_length, None if solver is None else tuple(solver))


def for_config(config: Any) -> Env:
  """The env a `Config` trains on: its task, time limit and MJX solver settings."""
  solver = (config.solver_iterations, config.solver_ls_iterations)
  return load(config.env, config.episode_length, solver)
