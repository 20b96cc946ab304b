"""Each seed's final policy played two ways on the same evaluation episodes: its mean action (the
deterministic `eval/return` of training) and a sample of it (the stochastic policy), both branches
of a vmapped-seeds pair run. Tells whether a low deterministic return is the policy's or its mean's.

  python experiments/sampled_vs_mean.py RUN [--episodes 128]

RUN is a pair run's folder (holding ppo/ and tpo/ with checkpoints); the episodes are the run's own
`eval_seed`, so the deterministic column equals the run's last `eval/return/seed<i>`.
"""

from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp

from tpo_jax import agent as agent_lib
from tpo_jax import envs, rollout
from tpo_jax import networks as networks_lib


def sampled_actor(networks, params):
  """The stochastic policy in rollout's actor signature: a sample of N(mean, std^2)."""

  def act(key, obs, state):
    del state
    mean, std = networks.policy(params, obs)
    return networks_lib.sample_action(key, mean, std), {}

  return act


def make_evaluator(env, networks, make_actor, episodes: int):
  """(params, obs_stats, key) -> eval return, compiled once and reused for every seed."""
  run = jax.jit(
    lambda params, obs_stats, key: rollout.evaluate(
      env, make_actor(networks, params), obs_stats, key, episodes
    )["eval/return"]
  )
  return lambda params, obs_stats, key: float(run(params, obs_stats, key))


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("run")
  p.add_argument("--episodes", type=int, default=128)
  args = p.parse_args(argv)
  for branch in ("ppo", "tpo"):
    path = os.path.join(args.run, branch, "checkpoints")
    agents = agent_lib.load_agents(path)  # every seed, the checkpoint read once
    first = agents[0]  # the seeds share env and network shapes
    env = envs.for_config(first.config)
    evaluators = [
      make_evaluator(env, first.networks, make, args.episodes)
      for make in (agent_lib.mean_actor, sampled_actor)
    ]
    key = jax.random.PRNGKey(first.config.eval_seed)
    rows = []
    for i, ag in enumerate(agents):
      returns = [run(ag.params, ag.obs_stats, key) for run in evaluators]
      std = jnp.mean(ag.networks.policy(ag.params, jnp.zeros((1, env.observation_size)))[1])
      rows.append(
        f"seed {ag.config.seed + i}: mean {returns[0]:.1f}, sampled {returns[1]:.1f}"
        f" (std {float(std):.2f})"
      )
    print(f"{branch}: " + "; ".join(rows), flush=True)


if __name__ == "__main__":
  main()
