"""One-factor-at-a-time ablations of the TPO phase, all branched from one shared PPO prefix.

    python experiments/branch_ablation.py experiments/ablations/pendulum_r2.json

A spec names the env, the seeds (vmapped in one program), the shared config (`base`), the
switch and final iterations, and the branches: each is a dict of Config overrides for the TPO
phase, or {"_ppo": 1} for PPO continued. Every branch starts from the same PPO state at the
switch, so they differ only in what the spec says. Rows (every 5 iterations, and the final one
with the deterministic eval return) go to `<spec>.jsonl` beside the spec, a table to `<spec>.md`.
The sweep runner (`python -m tpo_jax.sweep`) is for full runs; this script is for cheap ablations
of the second phase.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from tpo_jax import agent, envs, rollout, train_step
from tpo_jax import config as config_lib

KEYS = (
  "train/return",
  "tpo/policy_std",
  "ppo/policy_std",
  "search/chosen_visits",
  "search/sigma_ts",
  "train/reward_scale",
)


def _program(env_name, seeds, overrides, phases):
  c = config_lib.make(env_name, overrides={"num_seeds": seeds, **overrides})
  env = envs.for_config(c)
  init_fn, step_fn = train_step.make_train_step(c, env, phases)
  nets = train_step.make_networks(c, env)

  def evaluate(state):
    act = agent.mean_actor(nets, state.params)
    return rollout.evaluate(env, act, state.obs_stats, jax.random.PRNGKey(99), 16)["eval/return"]

  step = jax.jit(jax.vmap(step_fn, in_axes=(0, None)))
  return c, init_fn, step, jax.jit(jax.vmap(evaluate))


def run(spec: dict, out: str) -> None:
  env_name, seeds, base = spec["env"], spec["seeds"], spec.get("base", {})
  switch, total = spec["switch"], spec["total"]

  def log(branch, it, metrics, ev=None):
    row = {
      "branch": branch,
      "it": it,
      **{k: np.asarray(metrics[k]).tolist() for k in KEYS if k in metrics},
    }
    if ev is not None:
      row["eval"] = np.asarray(ev).tolist()
    with open(out, "a") as f:
      f.write(json.dumps(row) + "\n")

  _, init_fn, step, evaluate = _program(env_name, seeds, base, ("ppo",))
  keys = jax.random.split(jax.random.PRNGKey(spec.get("key", 0)), seeds)
  state = jax.jit(jax.vmap(init_fn))(keys)
  start = time.time()
  for it in range(switch):
    state, metrics = step(state, jnp.asarray(False))
    if it % 5 == 4:
      log("switch", it, metrics)
  log("switch", switch - 1, metrics, evaluate(state))
  print(f"PPO prefix: {switch} iterations in {time.time() - start:.0f} s", flush=True)
  prefix = state
  for name, overrides in spec["branches"].items():
    start = time.time()
    phases = ("ppo",) if overrides.get("_ppo") else ("tpo",)
    overrides = {k: v for k, v in overrides.items() if not k.startswith("_")}
    _, _, step, evaluate = _program(env_name, seeds, {**base, **overrides}, phases)
    state, flag = prefix, jnp.asarray(phases == ("tpo",))
    for it in range(switch, total):
      state, metrics = step(state, flag)
      if it % 5 == 4 and it != total - 1:
        log(name, it, metrics)
    ev = evaluate(state)
    log(name, total - 1, metrics, ev)
    print(
      f"{name}: {time.time() - start:.0f} s, train/return "
      f"{np.round(np.asarray(metrics['train/return']), 1)}, eval {np.round(np.asarray(ev), 1)}",
      flush=True,
    )


def table(spec: dict, rows: list[dict]) -> str:
  finals = {r["branch"]: r for r in rows if "eval" in r}
  ppo = next((r for b, r in finals.items() if spec["branches"].get(b, {}).get("_ppo")), None)
  lines = [
    f"# {spec['name']}: {spec['description']}",
    "",
    f"env {spec['env']}, {spec['seeds']} vmapped seeds, shared settings {spec.get('base')}, "
    f"PPO for {spec['switch']} iterations then each branch to {spec['total']} "
    f"(T = 2048 steps per iteration).",
    "",
    "| branch | overrides | train/return (mean ± sd) | eval/return (mean ± sd) | "
    "seeds above PPO (train) | final policy std |",
    "|---|---|---|---|---|---|",
  ]
  for name, overrides in spec["branches"].items():
    if name not in finals:
      continue
    r = finals[name]
    tr, ev = r["train/return"], r["eval"]
    std = r.get("tpo/policy_std") or r.get("ppo/policy_std") or [float("nan")]
    above = (
      "—"
      if r is ppo or ppo is None
      else f"{sum(a > b for a, b in zip(tr, ppo['train/return'], strict=True))}/{len(tr)}"
    )
    sd = lambda x: statistics.stdev(x) if len(x) > 1 else 0.0
    lines.append(
      f"| {name} | `{json.dumps(overrides)}` | {statistics.mean(tr):.1f} ± {sd(tr):.1f} "
      f"| {statistics.mean(ev):.1f} ± {sd(ev):.1f} | {above} | "
      f"{statistics.mean(std):.3f} |"
    )
  sw = finals.get("switch")
  if sw:
    lines += [
      "",
      f"At the switch: train/return {statistics.mean(sw['train/return']):.1f}, "
      f"eval/return {statistics.mean(sw['eval']):.1f}.",
    ]
  return "\n".join(lines) + "\n"


def main() -> None:
  path = sys.argv[1]
  with open(path) as f:
    spec = json.load(f)
  out = os.path.splitext(path)[0] + ".jsonl"
  if "--table" not in sys.argv:
    if os.path.exists(out):
      os.remove(out)
    run(spec, out)
  with open(out) as f:
    rows = [json.loads(line) for line in f]
  with open(os.path.splitext(path)[0] + ".md", "w") as f:
    f.write(table(spec, rows))


if __name__ == "__main__":
  main()
