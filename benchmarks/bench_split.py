"""Where one training iteration's time goes: physics, networks, tree bookkeeping and SGD.

    python benchmarks/bench_split.py --env hopper --seeds 1,5 --out split_hopper.jsonl
    python benchmarks/bench_split.py --env hopper --solver_iterations 1 --solver_ls_iterations 4

Timed sub-programs, each jitted on its own (vmapped over the seeds, as training vmaps them),
compiled once, then the median of --repeats calls waited on with block_until_ready. For one
iteration of the preset (default `paper`: B = 128 envs x T = 16 steps, 10 epochs of minibatch 128,
S = K = 32):

  PPO  iteration   the whole `train_step.ppo_iteration`
       rollout     its T-step rollout with the sampling policy (physics + policy and value nets)
       physics     T calls of vmap(env.step) on the B envs, no networks (the rollout's floor)
       sgd         its `_sgd` (num_epochs x minibatches Adam steps) on that rollout's batch
  TPO  iteration   the whole `train_step.tpo_iteration`
       rollout     its T decisions of the tree search plus the T real steps
       physics     the env calls inside those searches alone: T x (S / P + 1) calls of
                   vmap(env.step) on B x P x K states (expand="all"; the root's expansion is
                   the +1), no networks
       networks    the network calls inside those searches alone: T x (S / P + 1) x (policy on
                   B x P leaves, value on B x P x K children)
       sgd         its `_sgd` on the TPO batch

Derived per phase: networks in the PPO rollout = rollout - physics; the TPO phase's tree
bookkeeping (selection, backup, gathers and the tree's writes) = rollout - physics - networks;
"rest" (GAE, normalisers, metrics) = iteration - rollout - sgd. A sub-program run alone can fuse
and schedule differently than inside the whole program, so the parts are estimates whose sum
need not equal the whole to the millisecond; the whole is measured too.

Prints a markdown table and appends one JSON line per (seeds, phase) to --out.
"""

from __future__ import annotations

import argparse
import functools
import json
import time

import jax
import jax.numpy as jnp

from tpo_jax import cli, envs, losses, normalizer
from tpo_jax import config as config_lib
from tpo_jax import rollout as rollout_lib
from tpo_jax import search as search_lib
from tpo_jax import train_step as ts

sys_time = time.perf_counter


def _time(fn, *args, repeats: int) -> tuple[float, float]:
  """(compile + first call seconds, median seconds of `repeats` later calls)."""
  start = sys_time()
  jax.block_until_ready(fn(*args))
  first = sys_time() - start
  times = []
  for _ in range(repeats):
    start = sys_time()
    jax.block_until_ready(fn(*args))
    times.append(sys_time() - start)
  times.sort()
  return first, times[len(times) // 2]


def _programs(config: config_lib.Config, env: envs.Env):
  """name -> fn(state) of one seed; every one reads what it needs from a TrainState."""
  nets = ts.make_networks(config, env)
  opt = ts.make_optimizer(config)
  search_config = config.search
  search_fn = search_lib.make_search_fn(env, nets, search_config)
  T, B, K = config.unroll_length, config.num_envs, config.search.num_actions
  P = search_config.parallel_simulations
  rounds = search_config.num_simulations // P + 1

  def rollout(state, act_fn):
    """The iteration's T-step rollout with `act_fn`: its transitions [T, B]."""
    value_fn = functools.partial(nets.value, state.params)
    return rollout_lib.rollout(
      env, act_fn, value_fn, state.obs_stats, state.env_state, state.episodes, state.key, T
    )[2]

  ppo_rollout = lambda state: rollout(state, ts.sampling_actor(nets, state.params))
  tpo_rollout = lambda state: rollout(state, ts.search_actor(config, nets, search_fn, state))

  def physics(state, calls: int, width: int):
    """`calls` batched env steps of B x width states copied from the envs, random actions."""
    states = jax.tree.map(lambda x: jnp.repeat(x, width, axis=0), state.env_state)
    actions = jax.random.uniform(state.key, (calls, B * width, env.action_size), minval=-1.0)

    def body(s, a):
      s = jax.vmap(env.step)(s, a)
      return s, jnp.sum(s.reward)

    return jax.lax.scan(body, states, actions)[1]

  def search_networks(state):
    obs = normalizer.normalize(state.obs_stats, state.env_state.obs)
    leaves = jnp.repeat(obs, P, axis=0)  # [B*P, O]
    children = jnp.repeat(obs, P * K, axis=0)  # [B*P*K, O]

    def body(carry, _):
      mean, std = nets.policy(state.params, leaves + carry)
      value = nets.value(state.params, children + carry)
      return carry + 1e-6 * (jnp.mean(mean) + jnp.mean(std) + jnp.mean(value)), None

    return jax.lax.scan(body, jnp.zeros(()), None, length=T * rounds)[0]

  def ppo_batch(state):
    tr = ppo_rollout(state)
    rewards = normalizer.scale_rewards(state.reward_stats, tr.reward, config.reward_clip)
    adv, targets = losses.gae(
      rewards, tr.value, tr.next_value, tr.terminated, tr.done, config.discount, config.gae_lambda
    )
    return losses.PPOBatch(
      obs=tr.obs,
      action=tr.action,
      log_prob=tr.extras["log_prob"],
      value=tr.value,
      advantage=adv,
      target=targets,
    )

  def updater(loss_fn, optimizer):
    """(state, data) -> params after the iteration's SGD on `data`."""
    return lambda state, data: ts.sgd(
      config, loss_fn, optimizer, state.params, state.opt_state, data, state.key, state.iteration
    )[0]

  def tpo_batch(state):
    # The TPO batch has the PPO batch's shapes; its targets' values do not change the cost.
    tr = ppo_rollout(state)
    replay = state.replay.push(
      tr.replace(extras={"mu": tr.action, "sigma": jnp.ones_like(tr.action)})
    )
    data = ts.tpo_data(config, nets, state.params, state.obs_stats, state.reward_stats, replay)
    return ts._merge_replay_and_time(data)

  tpo_opt = ts.make_optimizer(config, config.tpo_learning_rate)
  return {
    "ppo": {
      "iteration": lambda s: ts.ppo_iteration(config, env, nets, opt, s),
      "rollout": ppo_rollout,
      "physics": lambda s: physics(s, T, 1),
      "sgd": (ppo_batch, updater(ts.ppo_loss_fn(config, nets), opt)),
    },
    "tpo": {
      "iteration": lambda s: ts.tpo_iteration(config, env, nets, tpo_opt, search_fn, s),
      "rollout": tpo_rollout,
      "physics": lambda s: physics(s, T * rounds, P * K),
      "networks": search_networks,
      "sgd": (tpo_batch, updater(ts.tpo_loss_fn(config, nets), tpo_opt)),
    },
  }


def measure(config: config_lib.Config, phases, repeats: int) -> list[dict]:
  env = envs.for_config(config)
  init_fn, _ = ts.make_train_step(config, env, ("ppo",))
  seeds = config.num_seeds
  vm = (lambda f: jax.vmap(f)) if seeds > 1 else (lambda f: f)
  keys = jax.random.split(jax.random.PRNGKey(config.seed), seeds)
  state = jax.jit(vm(init_fn))(keys if seeds > 1 else keys[0])
  rows = []
  for phase in phases:
    parts = {}
    for name, fn in _programs(config, env)[phase].items():
      if isinstance(fn, tuple):  # (make the batch, the timed update on it)
        data = jax.jit(vm(fn[0]))(state)
        first, sec = _time(jax.jit(vm(fn[1])), state, data, repeats=repeats)
      else:
        first, sec = _time(jax.jit(vm(fn)), state, repeats=repeats)
      parts[name] = sec * 1e3
      parts[f"{name}_compile_s"] = round(first, 2)
      print(f"  {phase} {name}: {sec * 1e3:.1f} ms (first call {first:.1f} s)", flush=True)
    derived = {"rest": parts["iteration"] - parts["rollout"] - parts["sgd"]}
    if phase == "ppo":
      derived["networks"] = parts["rollout"] - parts["physics"]
    else:
      derived["tree_bookkeeping"] = parts["rollout"] - parts["physics"] - parts["networks"]
    rows.append(
      {"phase": phase, "seeds": seeds, **parts, **{f"{k}_ms": v for k, v in derived.items()}}
    )
  return rows


def _table(rows: list[dict]) -> str:
  head = "| phase | seeds | iteration ms | physics | networks | tree bookkeeping | sgd | rest |"
  lines = [head, "|---|---|---|---|---|---|---|---|"]
  for r in rows:
    nets = r.get("networks_ms", r.get("networks"))
    tree = r.get("tree_bookkeeping_ms")
    cells = [r["iteration"], r["physics"], nets, tree, r["sgd"], r["rest_ms"]]
    text = " | ".join("–" if c is None else f"{c:.1f}" for c in cells)
    lines.append(f"| {r['phase']} | {r['seeds']} | {text} |")
  return "\n".join(lines)


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--env", default="hopper")
  p.add_argument("--preset", default="paper")
  p.add_argument("--seeds", default="1,5", help="comma-separated numbers of vmapped seeds")
  p.add_argument("--phases", default="ppo,tpo")
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument(
    "--solver_iterations",
    type=int,
    default=None,
    help="MJX solver iterations (default: the config's)",
  )
  p.add_argument(
    "--solver_ls_iterations", type=int, default=None, help="line-search iterations (the config's)"
  )
  p.add_argument("--set", nargs="*", default=[], help="more config overrides, field=value")
  p.add_argument("--label", default="")
  p.add_argument("--out", default=None, help="append JSON lines here")
  args = p.parse_args()
  cli.silence_import_noise(import_mujoco=args.env in envs.MJX_ENVS)
  overrides = dict(kv.split("=", 1) for kv in args.set)
  for name in ("solver_iterations", "solver_ls_iterations"):  # unset: the task's ENV_DIFFS
    if getattr(args, name) is not None:
      overrides[name] = getattr(args, name)
  device = jax.devices()[0].device_kind
  rows = []
  for seeds in [int(x) for x in args.seeds.split(",")]:
    config = config_lib.make(args.env, args.preset, {**overrides, "num_seeds": seeds})
    print(f"{args.env} {args.preset} seeds={seeds} on {device}", flush=True)
    for row in measure(config, args.phases.split(","), args.repeats):
      row.update(
        env=args.env,
        preset=args.preset,
        device=device,
        jax=jax.__version__,
        label=args.label,
        solver=envs.solver_of(envs.for_config(config)),
        num_envs=config.num_envs,
        unroll_length=config.unroll_length,
        S=config.search.num_simulations,
        K=config.search.num_actions,
        P=config.search.parallel_simulations,
        overrides={k: str(v) for k, v in overrides.items()},
        date=time.strftime("%Y-%m-%d"),
      )
      rows.append(row)
      if args.out:
        with open(args.out, "a") as f:
          f.write(json.dumps(row) + "\n")
  print(f"\n{args.env}, {device}, solver {rows[0]['solver']}, times in ms per iteration")
  print(_table(rows))


if __name__ == "__main__":
  main()
