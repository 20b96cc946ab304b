"""Do hopper's children become rankable when each is an action held for h steps? (issue 39)

Offline, at a branch ablation's saved PPO prefix (.cache/prefix/, as experiments/action_critic.py
reads it): `--roots` roots from the sampling policy's play (t < `--max_time`), K children per
root drawn from N(mu, sigma) as the search draws them. For each hold length h, a child is the
action a_k played for h steps; then

  exact     its value to the episode's end, the policy's mean after the h steps (Q^mu_h; the
            physics is deterministic, so one rollout is exact);
  critic    the search's estimate for such a child: the h rewards and gamma^h v(s_h), with no
            bootstrap where the hold ends the episode (roots are far from the time limit, so
            that is a fall);

and the Spearman correlation over a root's K children of the two, mean over roots, beside the
spread of the exact values (the signal a search could find). h = 1 is the search as it is
(0.04 in experiments/ablations/hopper/horizon.jsonl); a hold whose critic ranks its children
well would be a search over held actions that costs h env calls per expansion, not 100.

  python experiments/held_actions.py experiments/ablations/hopper/candidates.json --holds 1 4 16
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import action_critic  # noqa: E402
import search_quality  # noqa: E402

from tpo_jax import normalizer, train_step  # noqa: E402


def held_values(env, nets, state, roots, actions, hold: int, discount: float, scale):
  """(exact [R, C], critic estimate [R, C]) of candidate actions [R, C, A] held `hold` steps from
  roots [R], raw reward units; after the hold the exact value follows the policy's mean."""
  norm = lambda obs: normalizer.normalize(state.obs_stats, obs)
  policy = lambda obs: nets.policy(state.params, norm(obs))[0]
  value = lambda obs: nets.value(state.params, norm(obs)) / scale
  r, c, a = actions.shape
  states = jax.tree.map(
    lambda x: jnp.broadcast_to(x[:, None], (r, c) + x.shape[1:]).reshape((r * c,) + x.shape[1:]),
    roots,
  )
  first = actions.reshape(r * c, a)
  step = jax.vmap(env.step)

  def one(carry, t):
    s, total, alive, weight = carry
    new = step(s, jnp.where(t < hold, first, policy(s.obs)))
    total = total + alive * weight * new.reward
    s = jax.tree.map(
      lambda n, o: jnp.where(jnp.reshape(alive > 0, (-1,) + (1,) * (n.ndim - 1)), n, o), new, s
    )
    alive = alive * (1.0 - new.done)
    return (s, total, alive, weight * discount), (total, s.obs, alive)

  init = (states, jnp.zeros(r * c), jnp.ones(r * c), jnp.float32(1.0))
  carry, (totals, observations, alives) = jax.lax.scan(one, init, jnp.arange(env.episode_length))
  exact = carry[1]
  # after step hold - 1: the h rewards, the state reached, whether the episode goes on
  at_hold, obs_hold, alive_hold = totals[hold - 1], observations[hold - 1], alives[hold - 1]
  critic = at_hold + alive_hold * discount**hold * value(obs_hold)
  return exact.reshape(r, c), critic.reshape(r, c)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("spec", help="a branch ablation spec whose PPO prefix is saved")
  p.add_argument("--seed_index", type=int, default=0)
  p.add_argument("--roots", type=int, default=64)
  p.add_argument("--max_time", type=int, default=300)
  p.add_argument("--holds", type=int, nargs="+", default=(1, 4, 16))
  p.add_argument("--out", default=None, help="append one JSON line")
  args = p.parse_args(argv)
  t0 = time.time()
  with open(args.spec) as f:
    spec = json.load(f)
  c, env, state = action_critic.prefix_state(spec, args.seed_index)
  nets = train_step.make_networks(c, env)
  key_roots, key_children = jax.random.split(jax.random.PRNGKey(0))
  roots, _, children = action_critic.roots_and_children(
    c, env, nets, state, key_roots, key_children, args.roots, args.max_time
  )
  k = c.search.num_actions
  scale = normalizer.reward_scale(state.reward_stats) if c.normalize_rewards else 1.0
  row = {"spec": os.path.basename(args.spec), "key": spec.get("key", 0)}
  row.update(seed_index=args.seed_index, roots=args.roots, children=k)
  for hold in args.holds:
    exact, critic = jax.jit(
      lambda r, a, hold=hold: held_values(env, nets, state, r, a, hold, c.search.discount, scale)
    )(roots, children)
    ranks = search_quality._ranks
    corr = jax.vmap(search_quality._corr)(ranks(critic), ranks(exact))
    row[f"rank/hold{hold}"] = float(jnp.mean(corr))
    row[f"spread/hold{hold}"] = float(jnp.mean(jnp.std(exact, -1)))
    row[f"mean/hold{hold}"] = float(jnp.mean(exact))
    print(
      f"hold {hold}: rank {row[f'rank/hold{hold}']:.3f}, spread {row[f'spread/hold{hold}']:.2f},"
      f" mean {row[f'mean/hold{hold}']:.1f} ({time.time() - t0:.0f} s)",
      flush=True,
    )
  action_critic.finish(row, t0, args.out)


if __name__ == "__main__":
  main()
