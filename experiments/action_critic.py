"""Can an action-conditioned critic rank a hopper node's children where v(s') cannot? (issue 39)

Offline, at a branch ablation's saved PPO prefix (experiments/branch_ablation.py, .cache/prefix/):

1. plays the prefix's sampling policy for `--envs` x `--steps` transitions (its own play, the
   data a TPO run would have), and computes GAE advantages with the prefix's critic at the
   running reward scale (lambda 0.95, the default, and 1);
2. fits an advantage model A(s, z), z = (a - mu(s)) / sigma(s), on them by least squares: an MLP
   over [normalised obs, z] (`mlp`), one linear in z, g(s) . z (`linear`: the local slope
   PPO's gradient follows), and one slope for every state, w . z (`global`: the batch's mean
   direction); 10% of the envs held out for the explained variance;
3. draws `--roots` roots from the same policy's play (t < `--max_time`), K children per root
   from N(mu, sigma), and their exact values Q^mu (the mean policy to the episode's end,
   deterministic physics), as experiments/search_quality.py does;
4. reports the Spearman correlation over a root's K children of Q^mu with: each fitted model,
   the search's one-step estimate r + gamma v(s'), and `--lookahead` steps of the mean.

The search's Q ranks hopper's children at 0.04 and 100 exact steps at 0.61
(experiments/ablations/hopper/horizon.jsonl). A model that ranks them well from the same data
is what a search could use instead of v(s') at its leaves.

  python experiments/action_critic.py experiments/ablations/hopper/candidates.json --seed_index 0
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import branch_ablation  # noqa: E402
import search_quality  # noqa: E402

from tpo_jax import config as config_lib  # noqa: E402
from tpo_jax import envs, losses, normalizer, rollout, train_step  # noqa: E402


class Advantage(nn.Module):
  """[normalised obs O, z A] -> A(s, z) []. `linear`: g(s) . z, g an MLP of s alone; `global`:
  w . z + b, one slope for every state."""

  kind: str
  hidden: tuple = (256, 256)

  @nn.compact
  def __call__(self, obs, z):
    if self.kind == "global":
      return nn.Dense(1)(z)[..., 0]
    x = obs if self.kind == "linear" else jnp.concatenate([obs, z], -1)
    for width in self.hidden:
      x = nn.tanh(nn.Dense(width)(x))
    if self.kind == "linear":
      return jnp.sum(nn.Dense(z.shape[-1])(x) * z, -1)
    return nn.Dense(1)(x)[..., 0]


def prefix_state(spec: dict, seed_index: int):
  """(config, env, one seed's TrainState) of the spec's cached PPO prefix."""
  base = spec.get("base", {})
  ident = json.dumps(
    [spec["env"], spec["seeds"], base, spec.get("key", 0), spec["switch"]], sort_keys=True
  )
  path = os.path.join(
    branch_ablation.CACHE, hashlib.sha256(ident.encode()).hexdigest()[:16] + ".pkl"
  )
  if not os.path.exists(path):
    raise SystemExit(f"{path}: no saved prefix; run branch_ablation.py SPEC --only switch first")
  with open(path, "rb") as f:
    state, _ = pickle.load(f)
  c = config_lib.make(spec["env"], overrides=base)
  state = jax.tree.map(lambda x: jnp.asarray(x[seed_index]), state)
  return c, envs.for_config(c), state


def collect(c, env, nets, state, key, num_envs: int, steps: int):
  """The policy's own play from fresh episodes: (obs [N, O], z [N, A], advantages {lambda: [N]},
  env index [N]), advantages in scaled reward units as the train step sees them."""
  params = state.params
  key_reset, key_roll = jax.random.split(key)
  env_state = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))
  _, _, tr, _ = rollout.rollout(
    env,
    train_step.sampling_actor(nets, params),
    lambda obs: nets.value(params, obs),
    state.obs_stats,
    env_state,
    rollout.init_episode_stats(num_envs),
    key_roll,
    steps,
  )
  scale = normalizer.reward_scale(state.reward_stats) if c.normalize_rewards else 1.0
  rewards = jnp.clip(tr.reward * scale, -c.reward_clip, c.reward_clip)
  adv = {}
  for lam in (0.95, 1.0):
    adv[lam], _ = losses.gae(
      rewards, tr.value, tr.next_value, tr.terminated, tr.done, c.discount, lam
    )
  mean, std = nets.policy(params, tr.obs)
  z = (tr.action - mean) / std
  flat = lambda x: x.reshape((-1,) + x.shape[2:])
  env_index = jnp.broadcast_to(jnp.arange(num_envs), tr.reward.shape)
  return flat(tr.obs), flat(z), {k: flat(v) for k, v in adv.items()}, flat(env_index)


def fit(kind: str, obs, z, target, key, epochs: int, held_out):
  """Least squares A(s, z) ~ target on the envs not held out; (params apply fn, held-out R^2)."""
  model = Advantage(kind)
  train = ~held_out
  scale = jnp.std(target[train])
  y = target / scale
  if kind == "global":  # linear least squares, in closed form
    design = jnp.concatenate([z, jnp.ones(z.shape[:1] + (1,))], -1)
    coef = jnp.linalg.lstsq(design[train], y[train])[0]
    resid = np.asarray(design @ coef - y)[np.asarray(held_out)]
    r2 = 1.0 - np.var(resid) / np.var(np.asarray(y)[np.asarray(held_out)])
    return (lambda o, zz: zz @ coef[:-1]), float(r2)
  params = model.init(key, obs[:1], z[:1])
  opt = optax.adam(3e-4)
  opt_state = opt.init(params)
  idx = np.flatnonzero(np.asarray(train))
  batch = 1024

  @jax.jit
  def update(params, opt_state, b):
    loss_fn = lambda p: jnp.mean(jnp.square(model.apply(p, obs[b], z[b]) - y[b]))
    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = opt.update(grads, opt_state)
    return optax.apply_updates(params, updates), opt_state, loss

  rng = np.random.default_rng(0)
  for _ in range(epochs):
    rng.shuffle(idx)
    for i in range(0, len(idx) - batch + 1, batch):
      params, opt_state, _ = update(params, opt_state, jnp.asarray(idx[i : i + batch]))
  pred = model.apply(params, obs, z)
  test = np.asarray(held_out)
  resid = np.asarray(pred - y)[test]
  r2 = 1.0 - np.var(resid) / np.var(np.asarray(y)[test])
  return (lambda o, zz: model.apply(params, o, zz)), float(r2)


def roots_and_children(c, env, nets, state, key_roots, key_children, num_roots, max_time):
  """Roots [R] of the policy's play at t < max_time, and K children per root drawn from the
  policy as the search draws them: (roots, noise z [R, K, A], actions mu + sigma z [R, K, A])."""
  roots = jax.jit(lambda k: search_quality.draw_roots(env, nets, state, k, num_roots, max_time))(
    key_roots
  )
  mean, std = nets.policy(state.params, normalizer.normalize(state.obs_stats, roots.obs))
  noise = jax.random.normal(key_children, (num_roots, c.search.num_actions, env.action_size))
  return roots, noise, mean[:, None] + std[:, None] * noise


def finish(row: dict, t0: float, out: str | None) -> None:
  """Prints the row (rounded) with its seconds, and appends it to `out` as one JSON line."""
  row["seconds"] = round(time.time() - t0, 1)
  print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}))
  if out:
    with open(out, "a") as f:
      f.write(json.dumps(row) + "\n")


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("spec", help="a branch ablation spec whose PPO prefix is saved")
  p.add_argument("--seed_index", type=int, default=0, help="which of the prefix's vmapped seeds")
  p.add_argument("--envs", type=int, default=64)
  p.add_argument("--steps", type=int, default=1000)
  p.add_argument("--epochs", type=int, default=20)
  p.add_argument("--roots", type=int, default=64)
  p.add_argument("--max_time", type=int, default=300)
  p.add_argument("--lookahead", type=int, nargs="*", default=(1, 30))
  p.add_argument("--out", default=None, help="append one JSON line")
  args = p.parse_args(argv)
  t0 = time.time()
  with open(args.spec) as f:
    spec = json.load(f)
  c, env, state = prefix_state(spec, args.seed_index)
  nets = train_step.make_networks(c, env)
  key_data, key_fit, key_roots, key_children = jax.random.split(jax.random.PRNGKey(0), 4)
  obs, z, adv, env_index = jax.jit(
    lambda k: collect(c, env, nets, state, k, args.envs, args.steps)
  )(key_data)
  held_out = env_index >= int(0.9 * args.envs)
  print(f"data: {obs.shape[0]} transitions in {time.time() - t0:.0f} s", flush=True)

  roots, noise, children = roots_and_children(
    c, env, nets, state, key_roots, key_children, args.roots, args.max_time
  )
  k = c.search.num_actions
  q_true, _ = jax.jit(
    lambda r, a: search_quality.mc_values(
      env, nets, state, r, a, jax.random.PRNGKey(1), 1, c.search.discount, True
    )
  )(roots, children)
  print(f"exact Q^mu of {args.roots} x {k} children: {time.time() - t0:.0f} s", flush=True)
  rank = lambda q: float(
    jnp.mean(
      jax.vmap(search_quality._corr)(search_quality._ranks(q), search_quality._ranks(q_true))
    )
  )
  scale = normalizer.reward_scale(state.reward_stats) if c.normalize_rewards else 1.0
  row = {
    "spec": os.path.basename(args.spec),
    "key": spec.get("key", 0),
    "seed_index": args.seed_index,
    "transitions": int(obs.shape[0]),
    "roots": args.roots,
    "children": k,
    "q/true_spread": float(jnp.mean(jnp.std(q_true, -1))),
  }
  for n in args.lookahead:
    q_n = jax.jit(
      lambda r, a, n=n: search_quality.lookahead_q(
        env, nets, state, r, a, n, c.search.discount, scale
      )
    )(roots, children)
    row[f"rank/lookahead{n}"] = rank(q_n)
  root_obs = normalizer.normalize(state.obs_stats, roots.obs)
  for kind in ("global", "linear", "mlp"):
    for lam, target in adv.items():
      apply, r2 = fit(kind, obs, z, target, key_fit, args.epochs, held_out)
      obs_k = jnp.broadcast_to(root_obs[:, None], (args.roots, k, root_obs.shape[-1]))
      pred = apply(obs_k, noise)
      row[f"rank/{kind}_lambda{lam:g}"] = rank(pred)
      row[f"r2/{kind}_lambda{lam:g}"] = r2
      print(f"{kind} lambda {lam:g}: held-out R^2 {r2:.3f}, rank {rank(pred):.3f}", flush=True)
  finish(row, t0, args.out)


if __name__ == "__main__":
  main()
