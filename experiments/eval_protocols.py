"""The same pair of final policies compared under two evaluation protocols.

    python experiments/eval_protocols.py RESULTS/pendulum/base/seeds0_1_2_3_4 [...] --out F.jsonl

For a pair run's folder (its `ppo/` and `tpo/` branches, each with vmapped seeds), every seed's
final deterministic policy plays

  own:     16 episodes keyed by split(PRNGKey(seed + 10000), num_seeds)[i], a different set per
           seed (the training loop's protocol before eval_seed; the same in both branches);
  common:  --episodes episodes keyed by PRNGKey(--eval_seed), the same for every seed and branch
           (the protocol since 2026-12-16).

and prints, per protocol, each branch's mean over seeds, P(TPO > PPO) over all pairs of seeds and
the paired win rate. The policies are the same in both rows: the difference is the measurement.
"""

from __future__ import annotations

import argparse
import functools
import json
import os

import jax
import numpy as np

from tpo_jax import agent as agent_lib
from tpo_jax import cli, envs
from tpo_jax import rollout as rollout_lib


def _returns(branch: str, keys: list, episodes: int) -> np.ndarray:
  """Final deterministic return of every seed of the branch, seed i on keys[i]."""
  agents = agent_lib.load_agents(branch)  # every seed, the checkpoint read once
  env = envs.for_config(agents[0].config)
  out = []
  for index, agent in enumerate(agents):
    act = agent_lib.mean_actor(agent.networks, agent.params)
    fn = functools.partial(rollout_lib.evaluate, env, act, agent.obs_stats, num_envs=episodes)
    out.append(float(jax.jit(fn)(keys[index])["eval/return"]))
  return np.array(out)


def _compare(ppo: np.ndarray, tpo: np.ndarray) -> dict:
  p = np.mean([(t > q) + 0.5 * (t == q) for t in tpo for q in ppo])
  return {
    "ppo": ppo.tolist(),
    "tpo": tpo.tolist(),
    "ppo_mean": float(ppo.mean()),
    "tpo_mean": float(tpo.mean()),
    "p_tpo_gt_ppo": float(p),
    "twins": f"{int(np.sum(tpo > ppo))}/{len(tpo)}",
  }


def protocols(run: str, episodes: int, eval_seed: int) -> list[dict]:
  config = agent_lib.load_agent(os.path.join(run, "ppo")).config
  n = config.num_seeds
  own = list(jax.random.split(jax.random.PRNGKey(config.seed + 10_000), n))
  common = [jax.random.PRNGKey(eval_seed)] * n
  rows = []
  for name, keys, count in (("own 16", own, 16), (f"common {episodes}", common, episodes)):
    ppo, tpo = (_returns(os.path.join(run, b), keys, count) for b in ("ppo", "tpo"))
    rows.append({"run": run, "protocol": name, **_compare(ppo, tpo)})
    print(json.dumps(rows[-1]), flush=True)
  return rows


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("runs", nargs="+", help="pair folders holding ppo/ and tpo/")
  p.add_argument("--episodes", type=int, default=128)
  p.add_argument("--eval_seed", type=int, default=10_000)
  p.add_argument("--out", default=None)
  args = p.parse_args()
  cli.silence_import_noise(import_mujoco=True)
  rows = [r for run in args.runs for r in protocols(run, args.episodes, args.eval_seed)]
  if args.out:
    with open(args.out, "a") as f:
      f.writelines(json.dumps(r) + "\n" for r in rows)
  print("| run | protocol | PPO mean | TPO mean | P(TPO > PPO) | TPO > own twin |")
  print("|---|---|---|---|---|---|")
  for r in rows:
    print(
      f"| {r['run']} | {r['protocol']} | {r['ppo_mean']:.1f} | {r['tpo_mean']:.1f} |"
      f" {r['p_tpo_gt_ppo']:.2f} | {r['twins']} |"
    )


if __name__ == "__main__":
  main()
