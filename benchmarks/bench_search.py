"""Benchmark of the tree search: decision latency, env steps/s inside the search against raw
vmapped env.step throughput at the same batch, and tree memory per env.

    python benchmarks/bench_search.py --env ant --batch 1,64,256,1024 --out search_ant.json
    python benchmarks/bench_search.py --env point --batch 1,8              # CPU, a few seconds
    python benchmarks/bench_search.py --env point --quality --parallel 1,2,4,8,16,32

Run with JAX_DEFAULT_MATMUL_PRECISION=highest, as training does, so the networks' matmuls cost what
they cost there (TF32 on an H100 would be faster and less accurate).

For each batch size B (and each P of --parallel) the same run measures:
  * latency: one jitted decision for B envs (compiled once, then --repeats calls, each waited on
    with block_until_ready; the median is reported);
  * search steps/s: env steps taken inside one decision / latency. expand="all" steps B*K states
    per round plus B*K for the root (B*K*(S+1)); state_storage="nodes" adds B*P per round;
    expand="lazy" steps B*P per round;
  * raw steps/s: a lax.scan of --raw-steps calls of jax.vmap(env.step) on the batch of one env
    call inside the search (B*P*K, or B*P for lazy), and the ratio of the two;
  * tree bytes per env: bytes of the Tree pytree (all its arrays, states included) / B.

--quality (point env only) plays episodes with the search as the actor for each P and reports the
return and the fraction of root visits on the best child, against the policy mean and the optimum
(see docs/search.md for the numbers).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import jax
import jax.numpy as jnp

from tpo_jax import cli, envs, networks, normalizer
from tpo_jax import config as config_lib
from tpo_jax import search as search_lib
from tpo_jax.search import SearchConfig
from tpo_jax.search_config import SearchConfigError

BENCH_SEARCH = {"temperature_mode": "greedy"}  # the played child: the most visited
# The flags this script had before they were generated, kept for the commands in the docs.
ALIASES = {
  "num_simulations": ("--sims",),
  "num_actions": ("--actions",),
  "state_storage": ("--storage",),
  "c_puct": ("--c-puct",),
  "virtual_loss": ("--virtual-loss",),
  "q_transform": ("--q-transform",),
}


def _ints(text: str) -> list[int]:
  return [int(x) for x in text.split(",") if x]


def _tree_bytes(tree) -> int:
  return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))


def _time(fn, *args, repeats: int) -> tuple[float, float]:
  """(compile + first call seconds, median seconds of `repeats` later calls)."""
  start = time.perf_counter()
  jax.block_until_ready(fn(*args))
  first = time.perf_counter() - start
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - start)
  return first, statistics.median(times)


def random_rollout(env, batch: int, num_steps: int, seed: int = 1):
  """(jitted rollout(states, actions) -> rewards [T, B], states [B], uniform actions [T, B, A]):
  a lax.scan of `num_steps` jax.vmap(env.step), the raw physics without networks. Resets use
  PRNGKey(seed), actions PRNGKey(seed + 1)."""
  keys = jax.random.split(jax.random.PRNGKey(seed), batch)
  states = jax.jit(jax.vmap(env.reset))(keys)
  shape = (num_steps, batch, env.action_size)
  actions = jax.random.uniform(jax.random.PRNGKey(seed + 1), shape, minval=-1.0)

  @jax.jit
  def rollout(states, actions):
    def body(s, a):
      s = jax.vmap(env.step)(s, a)
      return s, s.reward

    return jax.lax.scan(body, states, actions)[1]

  return rollout, states, actions


def _raw_throughput(env, batch: int, num_steps: int, repeats: int) -> float:
  """Env steps/s of a lax.scan of `num_steps` jax.vmap(env.step) on `batch` envs."""
  rollout, states, actions = random_rollout(env, batch, num_steps)
  _, seconds = _time(rollout, states, actions, repeats=repeats)
  return batch * num_steps / seconds


def memory(env, config: SearchConfig) -> dict:
  """Tree bytes per env from shapes alone (jax.eval_shape: nothing is compiled or run)."""
  net = networks.make_networks(env.observation_size, env.action_size)
  params = jax.eval_shape(net.init, jax.random.PRNGKey(0))
  stats = normalizer.init(env.observation_size)
  batch_size = 8
  roots = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(3), batch_size))
  search_fn = search_lib.make_search_fn(env, net, config)
  tree = jax.eval_shape(search_fn, params, stats, roots, jax.random.PRNGKey(0)).tree
  return {
    "env": env.name,
    "expand": config.expand,
    "storage": config.state_storage,
    "state_bytes": _tree_bytes(jax.eval_shape(env.reset, jax.random.PRNGKey(0))),
    "tree_bytes_per_env": _tree_bytes(tree) / batch_size,
    "states_bytes_per_env": _tree_bytes(tree.states) / batch_size,
  }


def bench(env, config: SearchConfig, batch_size: int, args) -> dict:
  net = networks.make_networks(env.observation_size, env.action_size)
  params = net.init(jax.random.PRNGKey(0))
  stats = normalizer.init(env.observation_size)
  roots = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), batch_size))
  search_fn = search_lib.make_search_fn(env, net, config)

  @jax.jit
  def decide(params, stats, roots, key):
    out = search_fn(params, stats, roots, key)
    return out.action, out.mean, out.std, out.visits  # what a rollout keeps; the tree is dropped

  tree = jax.eval_shape(search_fn, params, stats, roots, jax.random.PRNGKey(0)).tree
  state_bytes = _tree_bytes(jax.eval_shape(env.reset, jax.random.PRNGKey(0)))
  first, latency = _time(decide, params, stats, roots, jax.random.PRNGKey(4), repeats=args.repeats)
  steps = config.env_steps(batch_size)
  p, k = config.parallel_simulations, config.num_actions
  raw_batch = batch_size * p * (1 if config.lazy else k)
  raw = _raw_throughput(env, raw_batch, args.raw_steps, args.repeats)
  return {
    "env": env.name,
    "device": str(jax.devices()[0].device_kind),
    "batch": batch_size,
    "simulations": config.num_simulations,
    "actions": k,
    "parallel": p,
    "expand": config.expand,
    "storage": config.state_storage,
    "compile_s": first,
    "latency_ms": latency * 1e3,
    "search_steps_per_s": steps / latency,
    "raw_batch": raw_batch,
    "raw_steps_per_s": raw,
    "ratio": steps / latency / raw,
    "tree_bytes_per_env": _tree_bytes(tree) / batch_size,
    "state_bytes": state_bytes,
  }


# ------------------------------------------------------------------------------------------------
# Search quality against P on the point env.


def _optimal_value(env, obs, gamma=0.99, horizon=16):
  """V*(p) without time limit: each coordinate moves dt toward 0 per step (PointEnv)."""
  steps = jnp.arange(1, horizon + 1)
  gap = jnp.maximum(jnp.abs(obs)[..., None] - steps * env.dt, 0.0)
  return jnp.mean(-jnp.sum(gamma ** (steps - 1) * jnp.square(gap), axis=-1), axis=-1)


def quality(env, config: SearchConfig, batch_size: int, seed: int) -> dict:
  """Return of the search as actor over one episode of each of `batch_size` envs.

  The policy is a poor fixed one (mean -0.5 p where the optimum is clip(-4 p, -1, 1), std 0.6)
  and the value is the exact V*, so the numbers isolate the search.
  """

  def policy_fn(obs):
    return -0.5 * obs, jnp.full_like(obs, 0.6)

  def value_fn(obs):
    return _optimal_value(env, obs)

  def q_star(obs, actions):
    position = obs + env.dt * jnp.clip(actions, -1.0, 1.0)
    return -jnp.mean(jnp.square(position), -1) + config.discount * value_fn(position)

  @jax.jit
  def episode(key):
    key_reset, key_search = jax.random.split(key)
    roots = jax.vmap(env.reset)(jax.random.split(key_reset, batch_size))

    def step(carry, key):
      state, mean_state, best_state = carry
      out = search_lib.search(policy_fn, value_fn, env.step, state, key, config)
      best_child = jnp.argmax(q_star(state.obs[:, None], out.children_actions), -1)
      fraction = out.visits[jnp.arange(batch_size), best_child] / config.num_simulations
      state = jax.vmap(env.step)(state, out.action)
      mean_state = jax.vmap(env.step)(mean_state, policy_fn(mean_state.obs)[0])
      best_state = jax.vmap(env.step)(best_state, env.best_action(best_state.obs))
      rewards = (state.reward, mean_state.reward, best_state.reward)
      return (state, mean_state, best_state), (rewards, fraction)

    keys = jax.random.split(key_search, env.episode_length)
    _, (rewards, fraction) = jax.lax.scan(step, (roots, roots, roots), keys)
    return [jnp.mean(jnp.sum(r, axis=0)) for r in rewards], jnp.mean(fraction)

  (search_return, mean_return, best_return), fraction = episode(jax.random.PRNGKey(seed))
  return {
    "parallel": config.parallel_simulations,
    "virtual_loss": config.virtual_loss,
    "search_return": float(search_return),
    "policy_mean_return": float(mean_return),
    "optimal_return": float(best_return),
    "best_child_visit_fraction": float(fraction),
  }


# ------------------------------------------------------------------------------------------------
# Agreement of parallel simulations with the sequential search (any env).


def agreement(env, base: SearchConfig, parallels: list[int], batch_size: int, seed: int) -> list:
  """How close a search with P parallel simulations comes to the P = 1 search from the same
  states with the same random draws (so the same root children): the fraction of envs where it
  plays the same child, the total-variation distance of the root visit distributions, and the
  mean |mu_TS(P) - mu_TS(1)| in units of the policy's std. Networks are freshly initialised (the
  search's own bookkeeping is what differs between P values, not the networks)."""
  net = networks.make_networks(env.observation_size, env.action_size)
  params = net.init(jax.random.PRNGKey(seed))
  stats = normalizer.init(env.observation_size)
  roots = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed + 1), batch_size))
  key = jax.random.PRNGKey(seed + 2)

  def run(p):
    config = dataclasses.replace(base, parallel_simulations=p)
    return jax.jit(search_lib.make_search_fn(env, net, config))(params, stats, roots, key)

  ref = run(1)
  std = jnp.mean(net.policy(params, roots.obs)[1])
  rows = []
  for p in parallels:
    out = ref if p == 1 else run(p)
    visits = out.visits / jnp.sum(out.visits, -1, keepdims=True)
    ref_visits = ref.visits / jnp.sum(ref.visits, -1, keepdims=True)
    rows.append(
      {
        "env": env.name,
        "parallel": p,
        "rounds": base.num_simulations // p,
        "same_played_child": float(jnp.mean(out.action_index == ref.action_index)),
        "visits_tv_distance": float(jnp.mean(0.5 * jnp.sum(jnp.abs(visits - ref_visits), -1))),
        "mu_ts_error_in_std": float(jnp.mean(jnp.abs(out.mean - ref.mean)) / std),
      }
    )
  return rows


# ------------------------------------------------------------------------------------------------
# Shell.


def _table(rows: list[dict], keys: list[str]) -> str:
  def fmt(v):
    if isinstance(v, float):
      return f"{v:.4g}"
    return str(v)

  lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
  lines += ["| " + " | ".join(fmt(row[k]) for k in keys) + " |" for row in rows]
  return "\n".join(lines)


def main(argv=None):
  parser = argparse.ArgumentParser(
    description=__doc__.split("\n\n")[0], formatter_class=cli.HelpFormatter
  )
  parser.add_argument("--env", default="point", help=f"one of {', '.join(envs.ALL_ENVS)}")
  parser.add_argument("--batch", type=_ints, default=[1, 64, 256, 1024])
  parser.add_argument("--parallel", type=_ints, default=[1], help="P values, one row each")
  parser.add_argument("--repeats", type=int, default=5)
  parser.add_argument("--raw-steps", type=int, default=20)
  parser.add_argument("--quality", action="store_true", help="search quality against P (point)")
  parser.add_argument(
    "--agreement",
    action="store_true",
    help="played child / visits / mu_TS of each P against P = 1, same draws",
  )
  parser.add_argument("--memory", action="store_true", help="tree bytes per env only (no run)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--out", default=None, help="write the rows as JSON here")
  # Every search setting is a flag (SearchConfig's defaults: the ones that train), P excepted.
  cli.add_search_flags(parser, BENCH_SEARCH, "SearchConfig's", ALIASES, ("parallel_simulations",))
  args = parser.parse_args(argv)
  try:
    base = SearchConfig(**cli.search_overrides(args, BENCH_SEARCH))
  except (config_lib.ConfigError, SearchConfigError) as e:
    parser.error(str(e))

  env = envs.load(args.env)
  rows = []
  if args.quality:
    if args.env != "point":
      parser.error("--quality needs --env point (its optimum is known)")
    for p in args.parallel:
      config = dataclasses.replace(base, parallel_simulations=p)
      rows.append(quality(env, config, max(args.batch), args.seed))
    keys = list(rows[0])
  elif args.agreement:
    rows = agreement(env, base, sorted(set([1] + args.parallel)), max(args.batch), args.seed)
    keys = list(rows[0])
  elif args.memory:
    for expand, storage in (("all", "edges"), ("all", "nodes"), ("lazy", "nodes")):
      rows.append(memory(env, dataclasses.replace(base, expand=expand, state_storage=storage)))
    keys = list(rows[0])
  else:
    for b in args.batch:
      for p in args.parallel:
        rows.append(bench(env, dataclasses.replace(base, parallel_simulations=p), b, args))
    keys = [
      "env",
      "batch",
      "parallel",
      "expand",
      "storage",
      "latency_ms",
      "search_steps_per_s",
      "raw_batch",
      "raw_steps_per_s",
      "ratio",
      "tree_bytes_per_env",
      "compile_s",
    ]
  s, k = base.num_simulations, base.num_actions
  print(f"device: {jax.devices()[0].device_kind}; S={s} K={k} env={args.env}")
  print(_table(rows, keys))
  if args.out:
    with open(args.out, "w") as f:
      json.dump({"args": vars(args), "rows": rows}, f, indent=2)


if __name__ == "__main__":
  main()
