"""Where each seed's deterministic policy (its mean action) goes on the run's evaluation episodes:
how often its mean is past the box's edge, the policy's std on the states it reaches, and, on the
cartpole swing-up, how often the pole is upright (cos theta > 0.9) in the second half of an episode.
Both branches of a vmapped-seeds pair run. Tells a mean that leaves the states the search's play
trained it on (large std there, actions past the edge) from one that is simply weaker.

  python experiments/mean_actor_states.py RUN [--episodes 128]

RUN is a pair run's folder (holding ppo/ and tpo/ with checkpoints). The episodes are the run's own
`eval_seed` start states, each played for the whole time limit (a fixed-length scan: on tasks
without termination, such as the cartpole swing-up, the return is the run's `eval/return`).
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from tpo_jax import agent as agent_lib
from tpo_jax import envs, normalizer

UPRIGHT_COS = 0.9  # cos theta above this counts as upright (within about 26 degrees)


def make_player(env, networks, episodes: int):
  """(params, obs_stats, key) -> rewards [T, B], obs [T, B, O], mean [T, B, A], std [T, B, A] of
  the mean actor over `episodes` fresh episodes (reset keys as rollout.run_episodes draws them)."""

  @jax.jit
  def play(params, obs_stats, key):
    key_reset, _ = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(key_reset, episodes))

    def one_step(state, _):
      mean, std = networks.policy(params, normalizer.normalize(obs_stats, state.obs))
      state = jax.vmap(env.step)(state, mean)
      return state, (state.reward, state.obs, mean, std)

    return jax.lax.scan(one_step, state, None, length=env.episode_length)[1]

  return play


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
    play = make_player(env, first.networks, args.episodes)
    key = jax.random.PRNGKey(first.config.eval_seed)
    for i, ag in enumerate(agents):
      rewards, obs, mean, std = (np.asarray(x) for x in play(ag.params, ag.obs_stats, key))
      row = (
        f"{branch} seed {ag.config.seed + i}: return {rewards.sum(0).mean():.1f},"
        f" mean past the edge {np.mean(np.abs(mean) > 1.0):.2f} of steps,"
        f" std on its states {std.mean():.2f}"
      )
      if first.config.env == "cartpole_swingup":  # obs[1] = cos theta
        upright = obs[env.episode_length // 2 :, :, 1] > UPRIGHT_COS
        row += f", pole upright in the second half {upright.mean():.2f} of steps"
      print(row, flush=True)


if __name__ == "__main__":
  main()
