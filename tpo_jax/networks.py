"""Policy and value networks (paper §4): separate 64-64 tanh MLPs, no shared weights.

The policy outputs a diagonal Gaussian over the normalised action box [-1, 1]^A: a mean and a
standard deviation per dimension, both functions of the state (the paper's policy "outputs a vector
of means and variances"). Samples are not squashed; `Env.step` clips them into the box, so the
tree search's sampled children, μ_TS and σ_TS all live in the same unsquashed space as the policy.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

MIN_STD = 1e-3


class _MLP(nn.Module):
  hidden: Sequence[int]
  out: int
  out_scale: float

  @nn.compact
  def __call__(self, x):
    for width in self.hidden:
      x = nn.tanh(nn.Dense(width, kernel_init=nn.initializers.orthogonal(jnp.sqrt(2.0)))(x))
    return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class PolicyNetwork(nn.Module):
  """obs [..., O] -> (mean [..., A], std [..., A]); std = softplus(raw + b) + MIN_STD."""

  action_size: int
  hidden: Sequence[int] = (64, 64)
  init_std: float = 1.0

  @nn.compact
  def __call__(self, obs):
    raw = _MLP(self.hidden, 2 * self.action_size, out_scale=0.01)(obs)
    mean, raw_std = jnp.split(raw, 2, axis=-1)
    # Bias so that the initial std is `init_std`: softplus(b) + MIN_STD = init_std.
    bias = jnp.log(jnp.expm1(self.init_std - MIN_STD))
    std = jax.nn.softplus(raw_std + bias) + MIN_STD
    return mean, std


class ValueNetwork(nn.Module):
  """obs [..., O] -> value [...]."""

  hidden: Sequence[int] = (64, 64)

  @nn.compact
  def __call__(self, obs):
    return _MLP(self.hidden, 1, out_scale=1.0)(obs)[..., 0]


@struct.dataclass
class Params:
  policy: dict
  value: dict


@struct.dataclass
class Networks:
  """The two modules, bound to sizes; `policy`/`value` take *normalised* observations."""

  policy_module: PolicyNetwork = struct.field(pytree_node=False)
  value_module: ValueNetwork = struct.field(pytree_node=False)
  observation_size: int = struct.field(pytree_node=False)

  def init(self, key: jax.Array) -> Params:
    key_policy, key_value = jax.random.split(key)
    dummy = jnp.zeros((1, self.observation_size))
    return Params(
      policy=self.policy_module.init(key_policy, dummy),
      value=self.value_module.init(key_value, dummy),
    )

  def policy(self, params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    return self.policy_module.apply(params.policy, obs)

  def value(self, params: Params, obs: jax.Array) -> jax.Array:
    return self.value_module.apply(params.value, obs)


def make_networks(
  observation_size: int, action_size: int, hidden: Sequence[int] = (64, 64), init_std: float = 1.0
) -> Networks:
  return Networks(
    policy_module=PolicyNetwork(action_size, tuple(hidden), init_std),
    value_module=ValueNetwork(tuple(hidden)),
    observation_size=observation_size,
  )


def gaussian_log_prob(mean: jax.Array, std: jax.Array, action: jax.Array) -> jax.Array:
  """Log density of a diagonal Gaussian, summed over the last (action) axis. [..., A] -> [...]."""
  z = (action - mean) / std
  return jnp.sum(-0.5 * jnp.square(z) - jnp.log(std) - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def sample_action(key: jax.Array, mean: jax.Array, std: jax.Array) -> jax.Array:
  return mean + std * jax.random.normal(key, mean.shape)
