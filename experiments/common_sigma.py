"""Every seed's final policy of several branches, played by its mean and at common noise levels.

    python experiments/common_sigma.py runs/hopper-cpu-s0/ppo runs/hopper-cpu-literal-s0/tpo \
        [...] --sigma 0 0.3 --episodes 128 --out F.jsonl

Issue 39's test 2 asks whether a branch's training return rises because its policy improved or
because its std fell. Each branch folder (a run's `ppo/` or `tpo/` branch, or a single-phase run)
is read at its newest checkpoint, every vmapped seed of it; each seed's policy plays --episodes
episodes from PRNGKey(--eval_seed), the same for every seed and branch, once per --sigma: the
policy's mean plus N(0, sigma^2) noise (`agent.fixed_sigma_actor`; sigma 0 is the deterministic
`eval/return`). The policy's own std over the states it visits is training's
`ppo/policy_std` / `tpo/policy_std`.

Prints one JSON row per branch and a table; P(row > first branch) is over all pairs of seeds and
"twins" counts seeds that beat the first branch's same seed.
"""

from __future__ import annotations

import argparse
import functools
import json

import jax
import numpy as np

from tpo_jax import agent as agent_lib
from tpo_jax import cli, envs
from tpo_jax import rollout as rollout_lib
from tpo_jax.stats import probability_of_improvement


def branch_returns(path: str, sigmas: list[float], episodes: int, eval_seed: int) -> dict:
  """{"step", "returns": {sigma: [seeds]}} of the branch's newest checkpoint.

  The seeds' parameters and normalisers are stacked and evaluated in one vmapped program per
  sigma, every seed on the same episodes."""
  agents = agent_lib.load_agents(path)
  env, nets = envs.for_config(agents[0].config), agents[0].networks
  key = jax.random.PRNGKey(eval_seed)
  params = jax.tree.map(lambda *x: np.stack(x), *[a.params for a in agents])
  obs_stats = jax.tree.map(lambda *x: np.stack(x), *[a.obs_stats for a in agents])

  def returns(sigma, params, obs_stats):
    act = (
      agent_lib.fixed_sigma_actor(nets, params, sigma)
      if sigma > 0
      else agent_lib.mean_actor(nets, params)
    )
    return rollout_lib.evaluate(env, act, obs_stats, key, episodes)["eval/return"]

  out = {"branch": path, "step": agents[0].step, "returns": {}}
  for sigma in sigmas:
    fn = jax.jit(jax.vmap(functools.partial(returns, sigma)))
    out["returns"][sigma] = np.asarray(fn(params, obs_stats)).tolist()
  return out


def versus(rows: list[float], base: list[float]) -> tuple[float, str]:
  """P(a row seed > a base seed) over all pairs (ties count half), and twins won."""
  a, b = np.asarray(rows), np.asarray(base)
  return float(probability_of_improvement([a[None], b[None]])[0]), f"{int(np.sum(a > b))}/{len(a)}"


def main(argv: list[str] | None = None) -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("branches", nargs="+", help="branch folders; the first is the baseline")
  p.add_argument("--sigma", type=float, nargs="+", default=[0.0, 0.3])
  p.add_argument("--episodes", type=int, default=128)
  p.add_argument("--eval_seed", type=int, default=10_000)
  p.add_argument("--out", default=None, help="JSONL file the rows are appended to")
  args = p.parse_args(argv)
  cli.silence_import_noise(import_mujoco=True)
  rows = [branch_returns(b, args.sigma, args.episodes, args.eval_seed) for b in args.branches]
  base = rows[0]
  for row in rows:
    row["vs_first"] = {s: versus(row["returns"][s], base["returns"][s]) for s in args.sigma}
    line = {**row, "returns": {str(s): v for s, v in row["returns"].items()}}
    line["vs_first"] = {str(s): v for s, v in row["vs_first"].items()}
    line.update(episodes=args.episodes, eval_seed=args.eval_seed)
    print(json.dumps(line), flush=True)
    if args.out:
      with open(args.out, "a") as f:
        f.write(json.dumps(line) + "\n")
  head = " | ".join(f"σ = {s}: mean · P · twins" for s in args.sigma)
  print(f"| branch | step | {head} |")
  print("|---|---|" + "---|" * len(args.sigma))
  for row in rows:
    cells = " | ".join(
      f"{np.mean(row['returns'][s]):.0f} · {row['vs_first'][s][0]:.2f} · {row['vs_first'][s][1]}"
      for s in args.sigma
    )
    print(f"| {row['branch']} | {row['step']} | {cells} |")


if __name__ == "__main__":
  main()
