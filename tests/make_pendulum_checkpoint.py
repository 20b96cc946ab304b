"""Regenerates tests/data/pendulum_ppo: the saved PPO checkpoint the TPO regression guard
(tests/test_train.py::test_tpo_from_a_saved_pendulum_checkpoint_*) starts from: seed 0 of the
CPU suite's pendulum run at its switch (128 envs x 16 steps, 50 PPO iterations; train return
about -275, deterministic about -193, a critic that explains most of the return's variance).
  python tests/make_pendulum_checkpoint.py   (about a minute on CPU)
"""

import os
import shutil

import jax
import jax.numpy as jnp

from tpo_jax import checkpoint, envs, train_step
from tpo_jax import config as config_lib
from tpo_jax import train as train_cli

HERE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "pendulum_ppo")
OVERRIDES = {
  "num_envs": 128,
  "unroll_length": 16,
  "minibatch_size": 128,
  "num_epochs": 10,
  "total_steps": 128 * 16 * 100,
  "num_simulations": 8,
  "num_actions": 8,
}
PPO_ITERATIONS = 50


def config():
  return config_lib.make("pendulum", overrides=OVERRIDES)


def main():
  c = config()
  env = envs.load("pendulum", c.episode_length)
  init_fn, step_fn = train_step.make_train_step(c, env, ("ppo",))
  step_fn = jax.jit(step_fn)
  state = jax.jit(init_fn)(jax.random.PRNGKey(0))
  for _ in range(PPO_ITERATIONS):
    state, metrics = step_fn(state, jnp.asarray(False))
  print("train/return at the switch", float(metrics["train/return"]))
  shutil.rmtree(HERE, ignore_errors=True)
  saver = checkpoint.Checkpointer(os.path.join(HERE, "checkpoints"))
  saver.save(PPO_ITERATIONS, state, {**train_cli._expected_meta(c, env), "config": c.to_dict()})
  saver.close()


if __name__ == "__main__":
  main()
