"""Is the search a better actor than the policy it searches with? Whole episodes, one state.

At one saved state (a branch ablation's cached PPO prefix, `--prefix SPEC --seed_index I`; a
saved run, `--checkpoint PATH --seed_index I`, any seed of a vmapped run; with neither, the
task's guard checkpoint) this plays the same N fresh episodes with each actor and reports their
returns:

  mean      the policy's mean (training's deterministic evaluation, `eval/return`);
  sample    the policy's own draw mu + sigma * eps (PPO's training actor: `train/return`);
  CONFIG    the tree search with that state's networks and reward scale, its settings overridden
            by CONFIG (`k=v,k=v`, search_quality's form; 'default' for the config's own): the
            actor whose play is a TPO run's `train/return` (with training's Dirichlet noise and
            played-child rule, as the config says).

TPO improves a policy only if its search is a better actor than the policy it distils: this
measures that directly, without training. Every actor plays from the same reset keys (common
random numbers), so the per-episode differences are paired; `vs_sample` is the mean paired
difference from the `sample` actor and its standard error.

  python experiments/search_actor.py --prefix experiments/ablations/hopper/candidates.json \
      --seed_index 0 --episodes 16 --configs default lookahead=100,lookahead_at=root \
      --out experiments/ablations/hopper/search_actor.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import search_quality  # noqa: E402

from tpo_jax import agent as agent_lib  # noqa: E402
from tpo_jax import config as config_lib  # noqa: E402
from tpo_jax import envs, train_step  # noqa: E402
from tpo_jax import rollout as rollout_lib  # noqa: E402


def as_agent(c, env, state, where: str) -> agent_lib.Agent:
  """A prefix's or guard's TrainState as the Agent that agent.py's actors play."""
  nets = train_step.make_networks(c, env)
  fields = (state.params, state.obs_stats, state.reward_stats)
  return agent_lib.Agent(c, nets, *fields, meta={}, checkpoint=where, step=0)


def policy_actors(agent: agent_lib.Agent) -> dict:
  """The policy's two actors, act(key, env_state [B]) -> action [B, A]: its mean
  (`agent.policy_actor`) and its own draw (`agent.make_policy`, not deterministic)."""
  draw = agent_lib.make_policy(agent, deterministic=False)
  return {
    "mean": agent_lib.policy_actor(agent),
    "sample": lambda key, env_state: draw(env_state.obs, key),
  }


def play(env, act, key, episodes: int) -> tuple[np.ndarray, np.ndarray, float]:
  """(returns [N], lengths [N], seconds) of `episodes` fresh episodes in one batch."""
  run = jax.jit(lambda k: rollout_lib.run_episodes(env, act, k, episodes)[:2])
  compiled = run.lower(key).compile()
  start = time.time()
  total, length = jax.device_get(compiled(key))
  return np.asarray(total), np.asarray(length), time.time() - start


def paired(returns, base) -> tuple[float, float]:
  """(mean, SE) of the per-episode differences `returns - base` (the same episodes)."""
  diff = np.asarray(returns) - np.asarray(base)
  n = len(diff)
  return float(diff.mean()), float(diff.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0


def summary(returns: np.ndarray, lengths: np.ndarray, base: np.ndarray | None) -> dict:
  """Mean return and its SE, mean length; with `base`, the paired difference from it."""
  n = len(returns)
  out = {
    "return": float(returns.mean()),
    "return_se": float(returns.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
    "length": float(lengths.mean()),
    "returns": [round(float(r), 1) for r in returns],
  }
  if base is not None:
    out["vs_sample"], out["vs_sample_se"] = paired(returns, base)
  return out


def table(path: str) -> str:
  """The markdown table of a jsonl of these rows: per state, each actor's mean return (SE) and
  episode length, and its paired difference from the same episodes' `sample` row (SE)."""
  with open(path) as f:
    rows = [json.loads(line) for line in f if line.strip()]
  place = lambda r: (r["prefix"] or r["checkpoint"], r["seed_index"], r["seed"], r["episodes"])
  samples = {place(r): np.asarray(r["returns"]) for r in rows if r["actor"] == "sample"}
  lines = [
    "| state | episodes | actor | return (SE) | length | minus a policy draw's (SE) |",
    "|---|---|---|---|---|---|",
  ]
  for r in rows:
    where = f"{r['prefix'] or r['checkpoint']} / {r['seed_index']}"
    cell = "–"
    if r["actor"] != "sample" and place(r) in samples:
      cell = "{:+.0f} ({:.0f})".format(*paired(r["returns"], samples[place(r)]))
    lines.append(
      f"| {where} | {r['episodes']} | {r['actor']} | {r['return']:.0f} ({r['return_se']:.0f})"
      f" | {r['length']:.0f}"
      f" | {cell} |"
    )
  return "\n".join(lines)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--task", default="hopper", help="the task, without --prefix / --checkpoint")
  source = p.add_mutually_exclusive_group()
  source.add_argument(
    "--checkpoint", default=None, help="a run, checkpoints or step folder (seed --seed_index)"
  )
  source.add_argument(
    "--prefix", default=None, help="a branch ablation spec whose cached PPO prefix is read"
  )
  p.add_argument(
    "--seed_index", type=int, default=0, help="which vmapped seed of the prefix or checkpoint"
  )
  p.add_argument("--configs", nargs="*", default=["default"], help="search actors: k=v,k=v")
  p.add_argument(
    "--no_policy", action="store_true", help="skip the mean and sample actors (already measured)"
  )
  p.add_argument("--episodes", type=int, default=16)
  p.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes")
  p.add_argument("--out", default=None, help="append one JSON line per actor")
  p.add_argument("--table", default=None, help="print the markdown table of this jsonl and stop")
  args = p.parse_args(argv)
  if args.table:
    print(table(args.table))
    return

  if args.prefix:
    c, env, state = search_quality.load_prefix(args.prefix, args.seed_index, {})
    agent = as_agent(c, env, state, args.prefix)
  elif args.checkpoint is None:
    c, env, state = search_quality.load(args.task, None, {})  # the task's guard checkpoint
    agent = as_agent(c, env, state, "guard")
  else:
    agent = agent_lib.load_agent(args.checkpoint, seed_index=args.seed_index)
    agent = dataclasses.replace(
      agent, config=config_lib.with_overrides(agent.config, {"num_seeds": 1})
    )
    env = envs.for_config(agent.config)
  key = jax.random.PRNGKey(args.seed)
  base = None

  def report(name, cfg, returns, lengths, seconds, is_search):
    row = {
      "task": cfg.env,
      "prefix": args.prefix and os.path.basename(args.prefix),
      "seed_index": args.seed_index if args.prefix or args.checkpoint else None,
      "checkpoint": args.checkpoint,
      "actor": name,
      "search": dataclasses.asdict(cfg.search) if is_search else None,
      "episodes": args.episodes,
      "seed": args.seed,
      "device": jax.devices()[0].device_kind,
      "date": time.strftime("%Y-%m-%d", time.gmtime()),
      **summary(returns, lengths, None if name == "sample" else base),
      "seconds": round(seconds, 1),
    }
    shown = {k: round(v, 2) if isinstance(v, float) else v for k, v in row.items()}
    print(
      json.dumps({k: v for k, v in shown.items() if k not in ("search", "returns")}), flush=True
    )
    if args.out:
      with open(args.out, "a") as f:
        f.write(json.dumps(row) + "\n")

  if not args.no_policy:
    results = {
      name: play(env, act, key, args.episodes) for name, act in policy_actors(agent).items()
    }
    base = results["sample"][0]
    for name, result in results.items():
      report(name, agent.config, *result, is_search=False)
  for text in args.configs:
    c = config_lib.with_overrides(agent.config, search_quality.parse_overrides(text))
    act = agent_lib.search_actor(agent, env, c.search)
    report(text, c, *play(env, act, key, args.episodes), is_search=True)


if __name__ == "__main__":
  main()
