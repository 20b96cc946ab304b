"""One-factor-at-a-time ablations of the TPO phase, all branched from one shared PPO prefix.

    python experiments/branch_ablation.py experiments/ablations/pendulum_r2.json

A spec names the env, the seeds (vmapped in one program), the shared config (`base`), the
switch and final iterations, and the branches: each is a dict of Config overrides for the TPO
phase, or {"_ppo": 1} for PPO continued. Every branch starts from the same PPO state at the
switch, so they differ only in what the spec says. Rows (every 5 iterations, and the final one
with the deterministic eval return) go to `<spec>.jsonl` beside the spec, a table to `<spec>.md`.
The sweep runner (`python -m tpo_jax.sweep`) is for full runs; this script is for cheap ablations
of the second phase.

Optional spec fields: `eval_envs` (episodes per evaluation, default 16), `eval_key` (their PRNG
key, default 99; every branch is evaluated on the same episodes), `eval_sigma` (also play the
policy's mean plus N(0, eval_sigma^2) noise: every branch at one common exploration level, so a
branch's return is not its own sigma's), `eval_every` (evaluate inside the branches too, every
this many iterations, for curves), `keys` (more logged metrics). Run with `--only a,b` to run
only these branches (two processes on two cores; rows go to `<spec>.<a,b>.jsonl`; `--only
switch` runs the prefix alone), and with `--table` to rebuild the table from every jsonl of the
spec. The PPO prefix is saved under .cache/prefix/ and read back by any spec that shares its env,
seeds, base settings, key and switch. With `--resume` each branch also saves its state every 5
iterations and at its end under .cache/branch/, and a later run with `--resume` continues it from
there, bit for bit, appending to the rows already written (for branches longer than one process
may run); a finished branch is skipped, or continued if the spec's `total` grew.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import pickle
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from tpo_jax import agent, envs, rollout, train_step
from tpo_jax import config as config_lib

# Saved PPO prefixes (ignored by git): a spec's branches may run in several processes, or later.
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE = os.path.join(ROOT, ".cache", "prefix")
BRANCHES = os.path.join(ROOT, ".cache", "branch")
KEYS = (
  "train/return",
  "tpo/policy_std",
  "ppo/policy_std",
  "search/chosen_visits",
  "search/sigma_ts",
  "train/reward_scale",
)


def _program(env_name, seeds, overrides, phases, spec):
  c = config_lib.make(env_name, overrides={"num_seeds": seeds, **overrides})
  env = envs.for_config(c)
  init_fn, step_fn = train_step.make_train_step(c, env, phases)
  nets = train_step.make_networks(c, env)
  key = jax.random.PRNGKey(spec.get("eval_key", 99))
  num_envs, sigma = spec.get("eval_envs", 16), spec.get("eval_sigma")

  def evaluate(state):
    act = agent.mean_actor(nets, state.params)
    out = {"eval": rollout.evaluate(env, act, state.obs_stats, key, num_envs)["eval/return"]}
    if sigma is not None:
      noisy = agent.fixed_sigma_actor(nets, state.params, sigma)
      out["eval_sigma"] = rollout.evaluate(env, noisy, state.obs_stats, key, num_envs)[
        "eval/return"
      ]
    return out

  step = jax.jit(jax.vmap(step_fn, in_axes=(0, None)))
  return c, init_fn, step, jax.jit(jax.vmap(evaluate))


def _dump(path: str, obj) -> None:
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path + ".tmp", "wb") as f:
    pickle.dump(jax.device_get(obj), f)
  os.replace(path + ".tmp", path)


def _prefix(ident: str, switch: int, init, step, log):
  """The PPO prefix's (state, metrics): read from the cache, or run from `init()` and saved."""
  cache = os.path.join(CACHE, hashlib.sha256(ident.encode()).hexdigest()[:16] + ".pkl")
  if os.path.exists(cache):
    with open(cache, "rb") as f:
      state, metrics = pickle.load(f)
    print(f"PPO prefix: read from {cache}", flush=True)
    return state, metrics
  start, state = time.time(), init()
  for it in range(switch):
    state, metrics = step(state, jnp.asarray(False))
    if it % 5 == 4:
      log("switch", it, metrics)
  _dump(cache, (state, metrics))
  print(f"PPO prefix: {switch} iterations in {time.time() - start:.0f} s", flush=True)
  return state, metrics


def _logged(out: str, branch: str) -> bool:
  """Whether `out` (a rows file, perhaps not there yet) already holds a row of `branch`."""
  if not os.path.exists(out):
    return False
  with open(out) as f:
    return any(json.loads(line)["branch"] == branch for line in f if line.strip())


def _restore(path: str | None, settings: str, prefix, switch: int, total: int):
  """Where a branch starts: (state, next iteration), the prefix's or the one saved at `path`,
  checked against the branch it is to continue (next iteration `total`: it has finished)."""
  if path is None or not os.path.exists(path):
    return prefix, switch
  with open(path, "rb") as f:
    state, first, was = pickle.load(f)
  if was != settings or first > total:
    sys.exit(f"{path}: saved with other settings or past iteration {total}; remove it to restart")
  done = " (finished)" if first == total else ", resumed"
  print(f"{path}: saved at iteration {first}{done}", flush=True)
  return state, first


def run(spec: dict, out: str, only: list[str] | None = None, resume: str | None = None) -> None:
  """Runs the prefix and the branches, appending rows to `out`.

  resume: a path prefix; each branch's (state, next iteration, settings) is saved at
    `<resume>.<branch>.pkl` at every fifth iteration's row and at the branch's end, and read back,
    if there, before the branch starts; a saved state of other settings, or one past the spec's
    end, is an error.
  """
  env_name, seeds, base = spec["env"], spec["seeds"], spec.get("base", {})
  switch, total = spec["switch"], spec["total"]
  keys_logged = KEYS + tuple(spec.get("keys", ()))
  every = spec.get("eval_every")

  def log(branch, it, metrics, ev=None):
    row = {
      "branch": branch,
      "it": it,
      **{k: np.asarray(metrics[k]).tolist() for k in keys_logged if k in metrics},
    }
    for name, values in (ev or {}).items():
      row[name] = np.asarray(values).tolist()
    with open(out, "a") as f:
      f.write(json.dumps(row) + "\n")

  _, init_fn, step, evaluate = _program(env_name, seeds, base, ("ppo",), spec)
  keys = jax.random.split(jax.random.PRNGKey(spec.get("key", 0)), seeds)
  init = lambda: jax.jit(jax.vmap(init_fn))(keys)  # not needed where the prefix is cached
  # The prefix depends on these alone; specs (and processes) that share them share one PPO run.
  ident = json.dumps([env_name, seeds, base, spec.get("key", 0), switch], sort_keys=True)
  state, metrics = _prefix(ident, switch, init, step, log)
  if not (resume and _logged(out, "switch")):  # a resumed run's rows go on where they stopped
    log("switch", switch - 1, metrics, evaluate(state))
  prefix = state
  if only == ["switch"]:
    return
  for name, overrides in spec["branches"].items():
    if only and name not in only:
      continue
    start = time.time()
    phases = ("ppo",) if overrides.get("_ppo") else ("tpo",)
    overrides = {k: v for k, v in overrides.items() if not k.startswith("_")}
    _, _, step, evaluate = _program(env_name, seeds, {**base, **overrides}, phases, spec)
    saved = f"{resume}.{name}.pkl" if resume else None
    settings = json.dumps([ident, overrides, phases], sort_keys=True)
    state, first = _restore(saved, settings, prefix, switch, total)
    if first == total:
      continue  # finished
    flag = jnp.asarray(phases == ("tpo",))
    for it in range(first, total):
      state, metrics = step(state, flag)
      if it == total - 1:
        break
      if every and (it + 1 - switch) % every == 0:
        log(name, it, metrics, {f"{k}_at": v for k, v in evaluate(state).items()})
      elif it % 5 == 4:
        log(name, it, metrics)
      if saved and it % 5 == 4:
        # After its row, so a resumed branch writes none twice.
        _dump(saved, (state, it + 1, settings))
    ev = evaluate(state)
    log(name, total - 1, metrics, ev)
    if saved:
      _dump(saved, (state, total, settings))
    print(
      f"{name}: {time.time() - start:.0f} s, train/return "
      f"{np.round(np.asarray(metrics['train/return']), 1)}, eval "
      f"{np.round(np.asarray(ev['eval']), 1)}",
      flush=True,
    )


def _above(values, ppo_values) -> str:
  return f"{sum(a > b for a, b in zip(values, ppo_values, strict=True))}/{len(values)}"


def table(spec: dict, rows: list[dict]) -> str:
  finals = {r["branch"]: r for r in rows if "eval" in r}
  ppo = next((r for b, r in finals.items() if spec["branches"].get(b, {}).get("_ppo")), None)
  sigma = spec.get("eval_sigma")
  sd = lambda x: statistics.stdev(x) if len(x) > 1 else 0.0
  ms = lambda x: f"{statistics.mean(x):.1f} ± {sd(x):.1f}"
  fixed = f" | eval at sigma {sigma} (mean ± sd) | seeds above PPO" if sigma is not None else ""
  lines = [
    f"# {spec['name']}: {spec['description']}",
    "",
    f"env {spec['env']}, {spec['seeds']} vmapped seeds, shared settings {spec.get('base')}, "
    f"PPO for {spec['switch']} iterations then each branch to {spec['total']} "
    f"(T = 2048 steps per iteration); evaluations on {spec.get('eval_envs', 16)} common "
    f"episodes.",
    "",
    "| branch | overrides | train/return (mean ± sd) | seeds above PPO | eval/return (mean ± sd) "
    f"| seeds above PPO{fixed} | final policy std |",
    "|---|---|---|---|---|---|" + ("---|---|" if sigma is not None else "") + "---|",
  ]
  for name, overrides in spec["branches"].items():
    if name not in finals:
      continue
    r = finals[name]
    tr, ev = r["train/return"], r["eval"]
    std = r.get("tpo/policy_std") or r.get("ppo/policy_std") or [float("nan")]
    vs = lambda key, r=r: "—" if r is ppo or ppo is None else _above(r[key], ppo[key])
    cells = [name, f"`{json.dumps(overrides)}`", ms(tr), vs("train/return"), ms(ev), vs("eval")]
    if sigma is not None:
      cells += [ms(r["eval_sigma"]), vs("eval_sigma")]
    cells.append(f"{statistics.mean(std):.3f}")
    lines.append("| " + " | ".join(cells) + " |")
  sw = finals.get("switch")
  if sw:
    at_sigma = f", at sigma {sigma} {statistics.mean(sw['eval_sigma']):.1f}" if sigma else ""
    lines += [
      "",
      f"At the switch: train/return {statistics.mean(sw['train/return']):.1f}, "
      f"eval/return {statistics.mean(sw['eval']):.1f}{at_sigma}.",
    ]
  return "\n".join(lines) + "\n"


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("spec", help="the spec's JSON file (experiments/ablations/...)")
  p.add_argument("--only", type=lambda v: v.split(","), help="run only these branches: a,b")
  p.add_argument("--table", action="store_true", help="rebuild the table from the rows alone")
  p.add_argument("--resume", action="store_true", help="save branch states, continue from them")
  args = p.parse_args()
  path, only = args.spec, args.only
  try:
    with open(path) as f:
      spec = json.load(f)
  except (OSError, ValueError) as e:
    sys.exit(f"error: spec {path} cannot be read: {e}")
  unknown = sorted(set(only or ()) - set(spec.get("branches", {})) - {"switch"})
  if unknown:
    sys.exit(f"error: --only names no branch of {path}: {', '.join(unknown)}")
  stem = os.path.splitext(path)[0]
  out = f"{stem}.{','.join(only)}.jsonl" if only else f"{stem}.jsonl"
  resume = os.path.join(BRANCHES, os.path.basename(stem)) if args.resume else None
  if not args.table:
    if os.path.exists(out) and resume is None:
      os.remove(out)
    run(spec, out, only, resume)
  rows, seen = [], set()
  pattern = glob.escape(stem)
  for name in sorted(glob.glob(f"{pattern}.jsonl") + glob.glob(f"{pattern}.*.jsonl")):
    with open(name) as f:
      for line in f:
        row = json.loads(line)
        if row["branch"] == "switch" and row["branch"] in seen and "eval" in row:
          continue  # each process runs the same prefix; its rows are kept once
        rows.append(row)
    seen.update(r["branch"] for r in rows)
  with open(stem + ".md", "w") as f:
    f.write(table(spec, rows))


if __name__ == "__main__":
  main()
