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


def actors(ag: agent_lib.Agent):
  """(mean actor, sampling actor) in rollout's signature."""

  def sampled(key, obs, state):
    del state
    mean, std = ag.networks.policy(ag.params, obs)
    return networks_lib.sample_action(key, mean, std), {}

  return agent_lib.mean_actor(ag.networks, ag.params), sampled


def evaluate(env, act, obs_stats, key, episodes: int) -> float:
  run = jax.jit(lambda k: rollout.evaluate(env, act, obs_stats, k, episodes))
  return float(run(key)["eval/return"])


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("run")
  p.add_argument("--episodes", type=int, default=128)
  args = p.parse_args(argv)
  for branch in ("ppo", "tpo"):
    path = os.path.join(args.run, branch, "checkpoints")
    seeds = agent_lib.load_agent(path).config.num_seeds
    rows = []
    for i in range(seeds):
      ag = agent_lib.load_agent(path, seed_index=i)
      env = envs.for_config(ag.config)
      key = jax.random.PRNGKey(ag.config.eval_seed)
      returns = [evaluate(env, act, ag.obs_stats, key, args.episodes) for act in actors(ag)]
      std = jnp.mean(ag.networks.policy(ag.params, jnp.zeros((1, env.observation_size)))[1])
      rows.append(
        f"seed {ag.config.seed + i}: mean {returns[0]:.1f}, sampled {returns[1]:.1f}"
        f" (std {float(std):.2f})"
      )
    print(f"{branch}: " + "; ".join(rows), flush=True)


if __name__ == "__main__":
  main()
