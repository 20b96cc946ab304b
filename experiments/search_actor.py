"""Is the search a better actor than the policy it searches with? Whole episodes, one state.

At one saved state (a branch ablation's cached PPO prefix, `--prefix SPEC --seed_index I`, or a
single-seed run's checkpoint) this plays the same N fresh episodes with each actor and reports
their returns:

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

from tpo_jax import normalizer, train_step  # noqa: E402
from tpo_jax import rollout as rollout_lib  # noqa: E402
from tpo_jax import search as search_lib  # noqa: E402


def policy_actors(nets, state) -> dict:
  """The policy's two actors, act(key, env_state [B]) -> action [B, A]."""

  def dist(obs):
    return nets.policy(state.params, normalizer.normalize(state.obs_stats, obs))

  def mean(key, env_state):
    del key
    return dist(env_state.obs)[0]

  def sample(key, env_state):
    mu, sigma = dist(env_state.obs)
    return mu + sigma * jax.random.normal(key, mu.shape)

  return {"mean": mean, "sample": sample}


def search_act(c, env, nets, state):
  """The search as an actor, with rewards at the state's running scale (as in training)."""
  search_fn = search_lib.make_search_fn(env, nets, c.search)
  scale = normalizer.reward_scale(state.reward_stats) if c.normalize_rewards else 1.0

  def act(key, env_state):
    return search_fn(state.params, state.obs_stats, env_state, key, scale).action

  return act


def play(env, act, key, episodes: int) -> tuple[np.ndarray, np.ndarray, float]:
  """(returns [N], lengths [N], seconds) of `episodes` fresh episodes in one batch."""
  run = jax.jit(lambda k: rollout_lib.run_episodes(env, act, k, episodes)[:2])
  compiled = run.lower(key).compile()
  start = time.time()
  total, length = jax.device_get(compiled(key))
  return np.asarray(total), np.asarray(length), time.time() - start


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
    diff = returns - base
    out["vs_sample"] = float(diff.mean())
    out["vs_sample_se"] = float(diff.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0
  return out


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--task", default="hopper", help="the task, without --prefix / --checkpoint")
  source = p.add_mutually_exclusive_group()
  source.add_argument("--checkpoint", default=None, help="a single-seed run's checkpoints folder")
  source.add_argument(
    "--prefix", default=None, help="a branch ablation spec whose cached PPO prefix is read"
  )
  p.add_argument("--seed_index", type=int, default=0, help="with --prefix: which vmapped seed")
  p.add_argument("--configs", nargs="*", default=["default"], help="search actors: k=v,k=v")
  p.add_argument(
    "--no_policy", action="store_true", help="skip the mean and sample actors (already measured)"
  )
  p.add_argument("--episodes", type=int, default=16)
  p.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes")
  p.add_argument("--out", default=None, help="append one JSON line per actor")
  args = p.parse_args(argv)

  def load(overrides):
    if args.prefix:
      return search_quality.load_prefix(args.prefix, args.seed_index, overrides)
    return search_quality.load(args.task, args.checkpoint, overrides)

  key = jax.random.PRNGKey(args.seed)
  c, env, state = load({})
  nets = train_step.make_networks(c, env)
  base = None

  def report(name, cfg, returns, lengths, seconds, is_search):
    row = {
      "task": cfg.env,
      "prefix": args.prefix and os.path.basename(args.prefix),
      "seed_index": args.seed_index if args.prefix else None,
      "checkpoint": args.checkpoint,
      "actor": name,
      "search": dataclasses.asdict(cfg.search) if is_search else None,
      "episodes": args.episodes,
      "seed": args.seed,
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
    actors = policy_actors(nets, state)
    results = {name: play(env, act, key, args.episodes) for name, act in actors.items()}
    base = results["sample"][0]
    for name, result in results.items():
      report(name, c, *result, is_search=False)
  for text in args.configs:
    c_search, env_search, state_search = load(search_quality.parse_overrides(text))
    nets_search = train_step.make_networks(c_search, env_search)
    act = search_act(c_search, env_search, nets_search, state_search)
    report(text, c_search, *play(env_search, act, key, args.episodes), is_search=True)


if __name__ == "__main__":
  main()
