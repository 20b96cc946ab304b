"""How good are the search's choices? Each root child's Q against its Monte Carlo value.

At a saved PPO switch checkpoint (default: a regression guard's, tests/data/<task>_ppo) this
draws R root states from the sampling policy's own play, runs one search per root, and estimates
every root child's true value Q^pi(s, a_k) = r(s, a_k) + sum_t gamma^t r_t by M rollouts of the
sampling policy to the episode's end (common random numbers: child k of a root and the extra
candidates below all follow the same M noise sequences). It then asks what a decision is worth:

  gain/played     Q^pi(played child) - mean_k Q^pi(a_k): what the search's pick adds over an action
                  sampled from the policy (PPO's actor) in one decision, in raw reward units.
  gain/oracle     max_k Q^pi(a_k) - mean_k Q^pi(a_k): what a perfect pick among the K would add.
  gain/policy_mean, gain/mu_ts   the same for the policy's mean action and for mu_TS (Eq. 3).
  gain/mu_ts_expected, gain/played_expected   the same for the mean over `--repeats` searches
                  of mu_TS and of the played action: the targets a regression onto many noisy
                  targets converges to; gain/greedy_expected for the mean of the highest-Q child;
                  gain/mu_ts_expected_x2, _x4 for mu + 2 or 4 (mean mu_TS - mu), to see whether
                  the direction is right and the step short; gain/slope_step for mu + 0.25 sigma
                  along the mean unit slope of a least-squares fit of the search's Q over the
                  children (Q as a local gradient). step/* is each target's distance
                  from the policy mean in its stds.
  gain/ppo_N, gain/tpo_N   (with --ppo_iterations / --tpo_iterations N ...) the same for the
                  policy's mean after N more PPO or TPO iterations from the loaded state: what
                  that much of each update realises per decision, beside the targets above.
  target/scatter  the std of mu_TS over the `repeats` searches of a root, in the policy's stds
                  (the noise Eq. 8 fits); target/shift the distance of their mean from the
                  policy's (the signal), the same units.
  q/rank_corr     Spearman correlation over the K children of the search's Q and Q^pi, mean over
                  roots (1 = the search ranks the children as the true values do).
  q/true_spread   std over the K children of Q^pi (the signal), mean over roots.
  q/rank_corr_lookaheadN   the same for an N-step lookahead of the policy mean from each child,
                  bootstrapped with the critic (N = 1 is the search's own estimate at expansion).
  q/error         std of the search's Q minus Q^pi, each centred per root (the noise the search
                  sees), raw units; q/mc_error the Monte Carlo estimate's own standard error (of a
                  child's value relative to its siblings', the same noise).

  python experiments/search_quality.py --task reacher --configs default q_transform=none \
      "num_simulations=16,num_actions=16" --out experiments/ablations/search_quality.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
import time

import jax
import jax.numpy as jnp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

import make_guard_checkpoint as fixture  # noqa: E402

from tpo_jax import config as config_lib  # noqa: E402
from tpo_jax import envs, normalizer, train_step  # noqa: E402
from tpo_jax import networks as networks_lib  # noqa: E402
from tpo_jax import search as search_lib  # noqa: E402
from tpo_jax import train as train_cli  # noqa: E402


def load(task: str, path: str | None, overrides: dict):
  """(config, env, TrainState) of a saved single-seed run. `path`: a run's checkpoints folder or
  one step in it (the run's config.json gives the settings), or None for the task's guard
  checkpoint."""
  if path is None:
    path = os.path.join(fixture.path(task), "checkpoints")
    c = config_lib.make(task, overrides={**fixture.OVERRIDES, **overrides})
  else:
    run = os.path.dirname(path.rstrip("/"))
    if os.path.basename(path.rstrip("/")).isdigit():  # checkpoints/<step>
      run = os.path.dirname(run)
    saved = config_lib.load_file(os.path.join(run, "config.json"))
    saved = {k: v for k, v in saved.items() if k in config_lib.FIELDS}  # not "mode"
    c = config_lib.with_overrides(config_lib.from_dict(saved), overrides)
  if c.num_seeds != 1:
    raise SystemExit(f"{path}: holds {c.num_seeds} vmapped seeds; this probe reads one")
  env = envs.for_config(c)
  init_fn, _ = train_step.make_train_step(c, env, ("tpo",))
  # restore_state reads a PPO checkpoint (no replay rollouts) into a TPO state of any replay size.
  target = jax.eval_shape(init_fn, jax.random.PRNGKey(1))
  state = train_cli.restore_state(c, target, path, train_cli._expected_meta(c, env))
  return c, env, state


def load_prefix(spec_path: str, seed_index: int, overrides: dict):
  """(config, env, TrainState) of one seed of a branch ablation's cached PPO prefix."""
  import action_critic  # it imports this module

  with open(spec_path) as f:
    spec = json.load(f)
  c, _, state = action_critic.prefix_state(spec, seed_index)
  c = config_lib.with_overrides(c, {"num_seeds": 1, **overrides})
  return c, envs.for_config(c), state


def _policy(nets, state):
  return lambda obs: nets.policy(state.params, normalizer.normalize(state.obs_stats, obs))


def draw_roots(env, nets, state, key, num_roots: int, max_time: int):
  """R states of the sampling policy's play, root r at time t_r ~ U{0, .., max_time - 1}."""
  policy = _policy(nets, state)
  key_reset, key_time, key_play = jax.random.split(key, 3)
  states = jax.vmap(env.reset)(jax.random.split(key_reset, num_roots))
  times = jax.random.randint(key_time, (num_roots,), 0, max_time)

  def body(carry, key_t):
    states, roots = carry
    roots = jax.tree.map(
      lambda r, s: jnp.where(jnp.reshape(states.time == times, (-1,) + (1,) * (s.ndim - 1)), s, r),
      roots,
      states,
    )
    mean, std = policy(states.obs)
    action = networks_lib.sample_action(key_t, mean, std)
    return (jax.vmap(env.step)(states, action), roots), None

  (_, roots), _ = jax.lax.scan(body, (states, states), jax.random.split(key_play, max_time))
  return roots


def mc_values(
  env, nets, state, roots, actions, key, num_rollouts: int, discount: float, deterministic=False
):
  """Q^pi(s_r, a) for roots [R] and candidate actions [R, C, A]: the mean over M rollouts of the
  discounted raw return to the episode's end, the same M noise sequences for every candidate.
  Returns (mean [R, C], standard error [R, C] of each candidate's value relative to the mean of
  the C, which is what comparisons between candidates see)."""
  policy = _policy(nets, state)
  r, c, a = actions.shape
  m = num_rollouts
  tile = lambda x: jnp.broadcast_to(x[:, None, None], (r, c, m) + x.shape[1:]).reshape(
    (r * c * m,) + x.shape[1:]
  )
  states = jax.tree.map(tile, roots)
  first = jnp.broadcast_to(actions[:, :, None], (r, c, m, a)).reshape(r * c * m, a)
  horizon = env.episode_length
  # one key per (root, rollout) and step, shared by the C candidates
  keys = jax.random.split(key, horizon * r * m).reshape(horizon, r, 1, m, -1)
  keys = jnp.broadcast_to(keys, (horizon, r, c, m, keys.shape[-1])).reshape(horizon, r * c * m, -1)

  states = jax.vmap(env.step)(states, first)
  total = states.reward
  alive = 1.0 - states.done

  def body(carry, keys_t):
    states, total, alive, weight = carry
    mean, std = policy(states.obs)
    noise = jax.vmap(lambda k: jax.random.normal(k, (a,)))(keys_t)
    new = jax.vmap(env.step)(states, mean if deterministic else mean + std * noise)
    total = total + alive * weight * new.reward
    alive = alive * (1.0 - new.done)
    return (new, total, alive, weight * discount), None

  init = (states, total, alive, jnp.full_like(total, discount))
  (_, total, _, _), _ = jax.lax.scan(body, init, keys[: horizon - 1])
  total = total.reshape(r, c, m)
  # the error that matters is that of differences between candidates (common random numbers)
  relative = total - jnp.mean(total, axis=1, keepdims=True)
  return jnp.mean(total, -1), jnp.std(relative, -1) / jnp.sqrt(m)


def lookahead_q(env, nets, state, roots, actions, steps: int, discount: float, scale):
  """r(s, a) plus `steps` - 1 steps of the policy's mean, bootstrapped with the critic:
  sum_{i<n} gamma^i r_i + gamma^n v(s_n), raw reward units. steps = 1 is the search's own
  r + gamma v(s') of an expanded child. roots [R], actions [R, C, A] -> [R, C]."""
  policy = _policy(nets, state)
  value = lambda obs: nets.value(state.params, normalizer.normalize(state.obs_stats, obs)) / scale
  r, c, a = actions.shape
  tile = lambda x: jnp.broadcast_to(x[:, None], (r, c) + x.shape[1:]).reshape(
    (r * c,) + x.shape[1:]
  )
  states = jax.vmap(env.step)(jax.tree.map(tile, roots), actions.reshape(r * c, a))
  total, alive, weight = states.reward, 1.0 - states.terminated, jnp.float32(discount)
  alive_done = 1.0 - states.done

  def one_step(_, carry):  # a loop, not unrolled: a long lookahead compiles like a short one
    states, total, alive, alive_done, weight = carry
    new = jax.vmap(env.step)(states, policy(states.obs)[0])
    total = total + alive_done * weight * new.reward
    alive = alive * jnp.where(alive_done > 0, 1.0 - new.terminated, 1.0)
    alive_done = alive_done * (1.0 - new.done)
    return new, total, alive, alive_done, weight * discount

  carry = (states, total, alive, alive_done, weight)
  states, total, alive, _, weight = jax.lax.fori_loop(0, steps - 1, one_step, carry)
  # a truncated episode is bootstrapped from where it stopped, as GAE does; a terminated one not
  total = total + alive * weight * value(states.obs)
  return total.reshape(r, c)


def _ranks(x):
  return jnp.argsort(jnp.argsort(x, axis=-1), axis=-1).astype(jnp.float32)


def _corr(x, y):
  x = x - x.mean(-1, keepdims=True)
  y = y - y.mean(-1, keepdims=True)
  return jnp.sum(x * y, -1) / jnp.sqrt(jnp.sum(x * x, -1) * jnp.sum(y * y, -1) + 1e-12)


def score(
  c,
  env,
  state,
  roots,
  key,
  num_rollouts: int,
  deterministic: bool = False,
  repeats: int = 8,
  lookahead_steps=(),
  continued=None,
) -> dict:
  """The row's figures (the module docstring's list) for one config at `roots` [R]: `repeats`
  searches per root, every root child and candidate target valued by `mc_values`. `continued`:
  {name: [R, A]} further candidates scored as gain/<name> and step/<name> (`continued_means`)."""
  nets = train_step.make_networks(c, env)
  key_search, key_mc = jax.random.split(key)
  scale = normalizer.reward_scale(state.reward_stats) if c.normalize_rewards else 1.0
  search_fn = search_lib.make_search_fn(env, nets, c.search)
  # `repeats` independent searches per root: the first is scored child by child; their mean
  # mu_TS and mean played action are what a regression onto many such targets converges to.
  many = jax.jit(jax.vmap(search_fn, in_axes=(None, None, None, 0, None)))
  outs = many(state.params, state.obs_stats, roots, jax.random.split(key_search, repeats), scale)
  out = jax.tree.map(lambda x: x[0], outs)
  mean, std = _policy(nets, state)(roots.obs)
  mu_bar = outs.mean.mean(0)
  greedy = jnp.argmax(outs.children_q, axis=-1)  # [n, R] the child of highest Q in each search
  greedy_bar = jnp.take_along_axis(outs.children_actions, greedy[..., None, None], 2)[:, :, 0]
  # The search's Q as a local slope: least squares Q_k ~ c + g . (a_k - mu) / sigma over the K
  # root children of each search, then a step of 0.25 sigma along the mean unit slope.
  z = (outs.children_actions - mean[None, :, None]) / std[None, :, None]  # [n, R, K, A]
  design = jnp.concatenate([jnp.ones(z.shape[:-1] + (1,)), z], -1)
  q_c = outs.children_q - outs.children_q.mean(-1, keepdims=True)
  normal = jnp.einsum("nrki,nrkj->nrij", design, design) + 1e-3 * jnp.eye(design.shape[-1])
  coef = jnp.linalg.solve(normal, jnp.einsum("nrki,nrk->nri", design, q_c)[..., None])[..., 0]
  slope = coef[..., 1:]
  unit = slope / (jnp.linalg.norm(slope, axis=-1, keepdims=True) + 1e-12)
  extra = {
    "policy_mean": mean,
    "slope_step": mean + 0.25 * std * unit.mean(0),
    "mu_ts": out.mean,
    "mu_ts_expected": mu_bar,
    "played_expected": outs.action.mean(0),
    "greedy_expected": greedy_bar.mean(0),
    "mu_ts_expected_x2": mean + 2 * (mu_bar - mean),
    "mu_ts_expected_x4": mean + 4 * (mu_bar - mean),
    **(continued or {}),
  }
  candidates = jnp.stack(list(extra.values()), axis=1)  # [R, E, A]
  candidates = jnp.concatenate([out.children_actions, candidates], axis=1)  # [R, K + E, A]
  q_true, q_se = jax.jit(
    lambda roots, candidates, key: mc_values(
      env, nets, state, roots, candidates, key, num_rollouts, c.search.discount, deterministic
    )
  )(roots, candidates, key_mc)
  k = c.search.num_actions
  q_children = q_true[:, :k]
  q_extra = {name: q_true[:, k + i] for i, name in enumerate(extra)}
  q_policy_mean, q_mu_expected = q_extra["policy_mean"], q_extra["mu_ts_expected"]
  base = q_children.mean(-1)
  played = jnp.take_along_axis(q_children, out.action_index[:, None], 1)[:, 0]
  q_search = out.children_q / scale  # raw units
  centred = lambda x: x - x.mean(-1, keepdims=True)
  rank = jax.vmap(_corr)(_ranks(q_search), _ranks(q_children))
  lookahead = {}
  for n in lookahead_steps:
    q_n = jax.jit(
      functools.partial(
        lookahead_q, env, nets, state, steps=n, discount=c.search.discount, scale=scale
      )
    )(roots, out.children_actions)
    lookahead[f"q/rank_corr_lookahead{n}"] = float(
      jnp.mean(jax.vmap(_corr)(_ranks(q_n), _ranks(q_children)))
    )
  gain = lambda q: float(jnp.mean(q - base))
  step = lambda target: float(jnp.mean(jnp.abs(target - mean) / std))
  return {
    "gain/played": gain(played),
    "gain/oracle": gain(q_children.max(-1)),
    **{f"gain/{name}": gain(q) for name, q in q_extra.items()},
    "gain/played_se": float(jnp.std(played - base) / jnp.sqrt(played.shape[0])),
    "gain/mu_ts_expected_over_mean_se": float(
      jnp.std(q_mu_expected - q_policy_mean) / jnp.sqrt(played.shape[0])
    ),
    "step/mu_ts_expected": step(outs.mean.mean(0)),
    # mu_TS's own scatter over the `repeats` searches of a root, and the shift of their mean,
    # both in the policy's stds per action dimension (mean over roots and dimensions): what
    # Eq. (8) fits as noise and as signal.
    "target/scatter": float(jnp.mean(jnp.std(outs.mean, axis=0) / std)),
    "target/shift": step(mu_bar),
    "step/played_expected": step(outs.action.mean(0)),
    "step/greedy_expected": step(greedy_bar.mean(0)),
    "step/slope_step": step(mean + 0.25 * std * unit.mean(0)),
    **{f"step/{name}": step(target) for name, target in (continued or {}).items()},
    "q/rank_corr": float(jnp.nanmean(rank)),
    **lookahead,
    "q/rank_corr_visits": float(jnp.mean(jax.vmap(_corr)(_ranks(out.visits * 1.0), q_children))),
    "q/true_spread": float(jnp.mean(jnp.std(q_children, -1))),
    "q/error": float(jnp.sqrt(jnp.mean(jnp.square(centred(q_search) - centred(q_children))))),
    "q/mc_error": float(jnp.sqrt(jnp.mean(jnp.square(q_se[:, :k])))),
    "q/mean_true": float(jnp.mean(base)),
    "search/chosen_visits": float(
      jnp.mean(jnp.take_along_axis(out.visits, out.action_index[:, None], 1))
    ),
    "roots_with_3_visited": int(jnp.sum(jnp.sum(out.visits > 0, -1) > 2)),
  }


def continued_means(c, env, state, roots, phase: str, iterations) -> dict:
  """{f"{phase}_{n}": [R, A]}: the policy's mean action at the roots after n more iterations of
  `phase` ("ppo" or "tpo", the config's own search) from `state`, for each n in `iterations`,
  with the normaliser those iterations left. Scored at the same roots and followed by the
  unchanged policy's mean, gain/<phase>_<n> is what n iterations of that update are worth per
  decision, on the scale of gain/mu_ts_expected (the fixed point Eq. 8 regresses to)."""
  nets = train_step.make_networks(c, env)
  step = jax.jit(train_step.make_train_step(c, env, (phase,))[1])
  out, flag = {}, jnp.asarray(phase == "tpo")
  for n in range(1, max(iterations) + 1):
    state, _ = step(state, flag)
    if n in iterations:
      out[f"{phase}_{n}"] = _policy(nets, state)(roots.obs)[0]
  return out


def parse_overrides(text: str) -> dict:
  if text == "default":
    return {}
  pairs = (item.split("=", 1) for item in text.split(","))
  return {k: json.loads(v) if v[:1].isdigit() or v[:1] in "-[{" else v for k, v in pairs}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--task", default="reacher")
  source = p.add_mutually_exclusive_group()
  source.add_argument(
    "--checkpoint",
    default=None,
    help="a single-seed run's checkpoints folder; default: tests/data/<task>_ppo/checkpoints",
  )
  source.add_argument(
    "--prefix",
    default=None,
    help="instead of --checkpoint: a branch ablation spec whose cached PPO prefix (.cache/prefix/)"
    " is read, one seed of it (--seed_index)",
  )
  p.add_argument("--seed_index", type=int, default=0, help="with --prefix: which vmapped seed")
  p.add_argument("--configs", nargs="+", default=["default"], help="k=v,k=v or 'default'")
  p.add_argument("--roots", type=int, default=128)
  p.add_argument("--rollouts", type=int, default=16)
  p.add_argument("--max_time", type=int, default=None, help="roots drawn at t < this")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument(
    "--lookahead",
    type=int,
    nargs="*",
    default=(),
    help="also rank the root's children by n-step mean-policy lookahead + critic, n = these",
  )
  p.add_argument(
    "--repeats", type=int, default=8, help="searches per root for the expected targets"
  )
  p.add_argument(
    "--follow",
    choices=("sample", "mean"),
    default="sample",
    help="after a candidate, follow the sampling policy (Q^pi, the critic's target) or its mean"
    " (Q^mu: what the deterministic policy's eval/return sees; noise-free on deterministic"
    " physics, so --rollouts 1 suffices)",
  )
  for phase in ("ppo", "tpo"):
    p.add_argument(
      f"--{phase}_iterations",
      type=int,
      nargs="*",
      default=(),
      help=f"also score the policy's mean after n more {phase.upper()} iterations (gain/{phase}_n)",
    )
  p.add_argument("--out", default=None, help="append one JSON line per config")
  args = p.parse_args(argv)
  for text in args.configs:
    t0 = time.time()
    overrides = parse_overrides(text)
    if args.prefix:
      c, env, state = load_prefix(args.prefix, args.seed_index, overrides)
    else:
      c, env, state = load(args.task, args.checkpoint, overrides)
    nets = train_step.make_networks(c, env)
    key_roots, key_score = jax.random.split(jax.random.PRNGKey(args.seed))
    max_time = args.max_time or max(env.episode_length - 10, 1)
    draw = functools.partial(draw_roots, env, nets, state, num_roots=args.roots, max_time=max_time)
    roots = jax.jit(draw)(key_roots)
    continued = {}
    for phase in ("ppo", "tpo"):
      if iterations := getattr(args, f"{phase}_iterations"):
        continued.update(continued_means(c, env, state, roots, phase, iterations))
    result = score(
      c,
      env,
      state,
      roots,
      key_score,
      args.rollouts,
      args.follow == "mean",
      args.repeats,
      args.lookahead,
      continued,
    )
    row = {
      "task": c.env,  # the checkpoint's or the prefix's own, whatever --task says
      "prefix": args.prefix and os.path.basename(args.prefix),
      "seed_index": args.seed_index if args.prefix else None,
      "config": text,
      "search": dataclasses.asdict(c.search),
      "roots": args.roots,
      "max_time": max_time,
      "rollouts": args.rollouts,
      "follow": args.follow,
      "seed": args.seed,
      **result,
      "seconds": round(time.time() - t0, 1),
    }
    print(
      json.dumps(
        {k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items() if k != "search"}
      )
    )
    if args.out:
      with open(args.out, "a") as f:
        f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
  main()
