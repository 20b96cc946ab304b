"""`python -m tpo_jax.evaluate` on a tiny point-env checkpoint; pictures of a few hopper steps.

The HTML viewer is a web page, so it is opened in a real headless browser (Debian's chromium,
offline): it must load without a JavaScript error and draw the robot. Videos need an offscreen GL
context; their test skips, naming why, where none exists.
"""

import json
import os
import shutil
import struct
import subprocess
import sys
import zlib

import jax
import numpy as np
import pytest

from tpo_jax import agent, checkpoint, envs, evaluate, normalizer, render, rollout, search, train
from tpo_jax import config as config_lib

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
NO_CHROMIUM = "chromium not installed (apt-get install -y chromium); CI installs it"
HOPPER_STEPS = 8


@pytest.fixture(scope="module")
def point_run(tmp_path_factory):
  """A run folder holding a 3-iteration PPO checkpoint of the point env."""
  run_dir = str(tmp_path_factory.mktemp("point-run"))
  config = config_lib.make(
    "point",
    overrides={
      "num_envs": 8,
      "unroll_length": 8,
      "minibatch_size": 32,
      "num_epochs": 1,
      "total_steps": 8 * 8 * 3,
      "num_simulations": 4,
      "num_actions": 4,
      "num_evals": 1,
      "num_eval_envs": 3,
    },
  )
  train.train(config, run_dir, phases=("ppo",), progress=False)
  return run_dir


def test_load_agents_reads_every_seed_of_a_vmapped_run_once(tmp_path):
  """load_agents: one Agent per seed of a vmapped-seeds checkpoint, each what load_agent gives for
  that seed_index; a seed the run does not hold is a one-line CheckpointError."""
  config = config_lib.make(
    "point",
    overrides={
      "num_seeds": 2,
      "num_envs": 8,
      "unroll_length": 8,
      "minibatch_size": 32,
      "num_epochs": 1,
      "total_steps": 8 * 8 * 2,
      "num_evals": 0,
    },
  )
  train.train(config, str(tmp_path), phases=("ppo",), progress=False)
  both = agent.load_agents(str(tmp_path))
  assert len(both) == 2
  for i, one in enumerate(both):
    alone = agent.load_agent(str(tmp_path), seed_index=i)
    equal = jax.tree.map(np.array_equal, one.params, alone.params)
    assert all(jax.tree.leaves(equal)) and one.step == alone.step
    assert np.array_equal(one.obs_stats.mean, alone.obs_stats.mean)
  differ = jax.tree.map(lambda a, b: not np.array_equal(a, b), both[0].params, both[1].params)
  assert any(jax.tree.leaves(differ))  # two seeds, two policies: the slices are not one seed's
  with pytest.raises(checkpoint.CheckpointError, match="holds 2 seed"):
    agent.load_agents(str(tmp_path), seed_indices=(2,))


def _main(args, capsys):
  rc = evaluate.main([str(a) for a in args])
  out, err = capsys.readouterr()
  return rc, out, err


def test_both_modes_write_the_statistics(point_run, tmp_path, capsys):
  path = tmp_path / "results.json"
  rc, out, _ = _main([point_run, "--episodes", 3, "--actors", "both", "--out", path], capsys)
  assert rc == 0
  report = json.loads(path.read_text())
  assert report["env"] == "point" and report["step"] == 3 and report["episodes"] == 3
  for actor in ("policy", "search"):
    r = report[actor]
    assert actor in out
    assert len(r["returns"]) == len(r["lengths"]) == 3
    assert all(1 <= n <= 50 for n in r["lengths"])
    assert r["return_mean"] == pytest.approx(np.mean(r["returns"]), rel=1e-6)
    assert r["return_std"] == pytest.approx(np.std(r["returns"]), rel=1e-5, abs=1e-6)
    assert r["length_mean"] == pytest.approx(np.mean(r["lengths"]))
    assert r["length_std"] == pytest.approx(np.std(r["lengths"]), abs=1e-6)
  # The search plays with the saved S and K, greedily and without root noise at test time.
  search = report["search_config"]
  assert (search["num_simulations"], search["num_actions"]) == (4, 4)
  assert (search["temperature_mode"], search["dirichlet_weight"]) == ("greedy", 0.0)
  # The policy actor is exactly agent.load_policy's mean, on rollout.evaluate's episodes.
  policy_fn, config = agent.load_policy(point_run)
  env = envs.load("point", config.episode_length)
  expected = rollout.evaluate(
    env,
    lambda k, obs, s: (policy_fn(s.obs), {}),
    normalizer.init(env.observation_size),
    jax.random.PRNGKey(config.eval_seed),  # the default seed: the saved eval_seed
    3,
  )
  assert report["policy"]["return_mean"] == pytest.approx(float(expected["eval/return"]), 1e-5)
  assert report["policy"]["return_std"] == pytest.approx(float(expected["eval/return_std"]), 1e-4)


def test_defaults_reproduce_the_logged_eval_return(point_run, tmp_path, capsys):
  """With no --episodes and no --seed, the policy plays training's evaluation episodes (the saved
  num_eval_envs from eval_seed, one batch): its mean return is the logged eval/return, exactly."""
  path = tmp_path / "r.json"
  rc, out, _ = _main([point_run, "--actors", "policy", "--out", path], capsys)
  assert rc == 0 and "training's evaluation episodes" in out
  report = json.loads(path.read_text())
  with open(os.path.join(point_run, "final_metrics.json")) as f:
    logged = json.load(f)
  assert (report["episodes"], report["seed"], report["training_episodes"]) == (3, 10_000, True)
  assert report["policy"]["return_mean"] == logged["eval/return"]
  assert report["policy"]["return_std"] == pytest.approx(logged["eval/return_std"], rel=1e-6)
  rc, _, _ = _main([point_run, "--actors", "policy", "--seed", 1, "--out", path], capsys)
  assert rc == 0 and not json.loads(path.read_text())["training_episodes"]


def test_actors_flag_and_its_old_spelling(point_run, tmp_path, capsys):
  """--actors picks the actors; --mode, its old spelling, still works with a note, and train's
  modes (pair, tpo, ppo) are refused in one line that says so. --dry-run writes nothing."""
  path = tmp_path / "r.json"
  rc, _, err = _main([point_run, "--mode", "policy", "--episodes", 2, "--out", path], capsys)
  assert rc == 0 and "note: --mode policy is now --actors policy" in err
  assert "search" not in json.loads(path.read_text())
  rc, _, err = _main([point_run, "--mode", "pair"], capsys)
  assert rc == 2 and "pair is a mode of train (pair, tpo, ppo)" in err and "--actors" in err
  rc, _, err = _main([point_run, "--mode", "policy", "--actors", "search"], capsys)
  assert rc == 2 and "give --actors once" in err
  dry = tmp_path / "dry.json"
  rc, out, _ = _main([point_run, "--dry-run", "--out", dry, "--num_simulations", 8], capsys)
  assert rc == 0 and out.startswith("dry run: point from ") and not dry.exists()
  assert "3 episodes of up to 50 steps per actor (policy, search), seed 10000" in out
  rc, _, err = _main(
    [point_run, "--dry-run", "--num_simulations", 8, "--parallel_simulations", 3], capsys
  )
  assert rc == 2 and "parallel_simulations 3 must divide num_simulations 8" in err


def test_viewer_script_is_package_data():
  """The viewer's JavaScript is tpo_jax/assets/viewer.js (package data), inlined in the page."""
  js = render.viewer_js()
  assert js.startswith("\n(function () {") and '"use strict"' in js and "</script" not in js


class _Exploding(envs.PointEnv):
  """The point env whose physics blow up (NaN observation) at step 3 of every episode."""

  def step(self, state, action):
    stepped = super().step(state, action)
    broken = stepped.time >= 3
    return stepped.replace(
      obs=jax.numpy.where(broken, jax.numpy.nan, stepped.obs),
      reward=jax.numpy.where(broken, jax.numpy.nan, 1.0),
    )


def test_training_and_cli_evaluation_share_one_loop_that_ends_on_broken_physics():
  """rollout.evaluate (training) and evaluate.run_episodes (the CLI) are one loop: an episode
  ends at its first non-finite step, counted with zero reward, in both."""
  env = _Exploding(action_size=2, episode_length=10)
  act = lambda key, state: jax.numpy.zeros((state.obs.shape[0], 2))
  key = jax.random.PRNGKey(0)
  total, length, _ = jax.jit(lambda k: evaluate.run_episodes(env, act, k, num_envs=3))(key)
  np.testing.assert_array_equal(total, [2.0, 2.0, 2.0])
  np.testing.assert_array_equal(length, [3.0, 3.0, 3.0])
  metrics = jax.jit(
    lambda k: rollout.evaluate(
      env, lambda k, obs, s: (act(k, s), {}), normalizer.init(env.observation_size), k, 3
    )
  )(key)
  assert float(metrics["eval/return"]) == 2.0 and float(metrics["eval/episode_length"]) == 3.0


def test_search_overrides_and_improves_on_the_policy_mean(point_run, tmp_path, capsys):
  # The flags override the saved S and K. The search ranks children by r + gamma v(s') at
  # training's reward scale, so it needs a critic: on the 3-iteration point run it need not beat
  # the mean; on the saved pendulum PPO checkpoint (a critic that explains most of the return's
  # variance) 16 simulations over 8 sampled actions do (-171 against -203 on these 8 episodes,
  # from its eval_seed).
  path = tmp_path / "results.json"
  rc, _, _ = _main(
    [
      point_run,
      "--episodes",
      8,
      "--batch_size",
      4,
      "--num_simulations",
      16,
      "--num_actions",
      8,
      "--out",
      path,
    ],
    capsys,
  )
  assert rc == 0
  report = json.loads(path.read_text())
  assert (report["search_config"]["num_simulations"], report["search_config"]["num_actions"]) == (
    16,
    8,
  )
  assert len(report["search"]["returns"]) == 8
  pendulum = os.path.join(os.path.dirname(__file__), "data", "pendulum_ppo")
  flags = ["--episodes", 8, "--num_simulations", 16, "--num_actions", 8, "--out", path]
  rc, _, _ = _main([pendulum, *flags], capsys)
  assert rc == 0
  report = json.loads(path.read_text())
  assert report["search"]["return_mean"] > report["policy"]["return_mean"] + 20.0, report


def test_the_cli_search_plays_at_trainings_reward_scale(point_run, tmp_path, capsys, monkeypatch):
  """The search scores children with rewards at the running scale training's search used (1 / std
  of the return, the checkpoint's reward_stats), so Q is in the value function's units."""
  real, scales = search.make_search_fn, []

  def recording(env, networks, config):
    search_fn = real(env, networks, config)

    def recorded(params, obs_stats, root, key, reward_scale=1.0):
      scales.append(float(reward_scale))
      return search_fn(params, obs_stats, root, key, reward_scale)

    return recorded

  monkeypatch.setattr(search, "make_search_fn", recording)
  rc, _, _ = _main(
    [point_run, "--episodes", 2, "--actors", "search", "--out", tmp_path / "r.json"], capsys
  )
  assert rc == 0 and scales
  raw, _ = checkpoint.restore_raw(point_run)
  returns = raw["reward_stats"]["returns"]
  stats = normalizer.RunningStats(returns["count"], returns["mean"], returns["m2"])
  training = 1.0 / float(stats.std[0])
  assert abs(training - 1.0) > 0.05  # the test means something: the scale is not 1
  assert scales == pytest.approx([training] * len(scales), rel=1e-6)
  assert agent.load_agent(point_run).reward_scale == pytest.approx(training, rel=1e-6)


def test_missing_or_corrupt_checkpoint_is_one_line_and_exit_2(point_run, tmp_path, capsys):
  rc, out, err = _main([tmp_path / "nowhere", "--episodes", 2], capsys)
  assert rc == 2 and out == ""
  missing = tmp_path / "nowhere"
  assert err.strip().splitlines()[-1] == f"error: checkpoint path {missing} does not exist"
  damaged = tmp_path / "damaged"
  shutil.copytree(point_run, damaged)
  for root, _, files in os.walk(damaged / "checkpoints" / "3" / "state"):
    for name in files:
      if name not in ("_METADATA", "_sharding"):
        open(os.path.join(root, name), "wb").close()
  rc, out, err = _main([damaged / "checkpoints" / "3"], capsys)
  assert rc == 2
  last = err.strip().splitlines()[-1]
  assert last.startswith("error: checkpoint ") and "corrupt" in last
  rc, _, err = _main([point_run, "--actors", "planning"], capsys)
  assert rc == 2 and "invalid choice" in err


def test_a_picture_that_cannot_be_made_fails_alone_with_exit_3(
  point_run, tmp_path, capsys, monkeypatch
):
  monkeypatch.setenv("MUJOCO_GL", "no-such-backend")  # no offscreen GL can be found
  path = tmp_path / "results.json"
  rc, _, err = _main(
    [
      point_run,
      "--episodes",
      2,
      "--actors",
      "policy",
      "--out",
      path,
      "--render",
      tmp_path / "episode.html",
      "--video",
      tmp_path / "episode.gif",
    ],
    capsys,
  )
  assert rc == 3
  assert "no offscreen OpenGL context found" in err and "MUJOCO_GL=osmesa" in err
  assert "env point has no MuJoCo model" in err
  report = json.loads(path.read_text())  # the evaluation itself is complete
  assert len(report["policy"]["returns"]) == 2
  assert len(report["pictures"]["errors"]) == 2
  assert not (tmp_path / "episode.html").exists() and not (tmp_path / "episode.gif").exists()


# ------------------------------------------------------------------------------------------------
# Pictures of a real MJX env: one hopper episode of a few random steps, recorded by the same loop
# the CLI uses.


@pytest.fixture(scope="module")
def hopper():
  env = envs.load("hopper", HOPPER_STEPS)

  def act(key, state):
    return jax.random.uniform(key, (state.obs.shape[0], env.action_size), minval=-1, maxval=1)

  run = jax.jit(lambda key: evaluate.run_episodes(env, act, key, num_envs=1, record=True))
  _, lengths, frames = jax.device_get(run(jax.random.PRNGKey(0)))
  frames = jax.tree.map(lambda x: x[: int(lengths[0]) + 1], frames)
  return env, frames


@pytest.mark.mjx
def test_frames_follow_the_episode(hopper):
  env, frames = hopper
  assert 2 <= frames.num_frames <= HOPPER_STEPS + 1
  assert frames.qpos.shape[1:] == (env.sys.mj_model.nq,)
  assert frames.pos.shape[1:] == (4, 3) and frames.rot.shape[1:] == (4, 4)
  assert np.all(np.isfinite(frames.pos))
  assert not np.allclose(frames.qpos[0], frames.qpos[-1])  # the robot moved
  np.testing.assert_allclose(np.linalg.norm(frames.rot, axis=-1), 1.0, atol=1e-4)


@pytest.mark.mjx
def test_html_viewer_references_no_url(hopper):
  env, frames = hopper
  page = render.html(env.sys, frames, env.dt, "hopper")
  assert "://" not in page and " src=" not in page and " href=" not in page
  data = page.split('id="trajectory">')[1].split("</script>")[0]
  payload = json.loads(data)
  assert len(payload["frames"]["pos"]) == frames.num_frames
  assert sorted(payload["geoms"]) == ["foot", "leg", "thigh", "torso", "world"]
  # brax's own page is the one that needs a network: three.js etc. come from CDNs.
  assert "https://unpkg.com/three" in render.html(env.sys, frames, env.dt, viewer="brax")


def _chromium(tmp_path, url, *flags):
  command = [
    CHROMIUM,
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    f"--user-data-dir={tmp_path / 'chromium-profile'}",
    "--enable-logging=stderr",
    "--v=0",
    "--window-size=640,480",
    "--virtual-time-budget=5000",
    *flags,
    url,
  ]
  return subprocess.run(command, capture_output=True, text=True, timeout=120)


def _read_png(path) -> np.ndarray:
  """Decodes an 8-bit, non-interlaced RGB(A) PNG (what chromium writes) into [H, W, C] uint8."""
  blob = open(path, "rb").read()
  assert blob[:8] == b"\x89PNG\r\n\x1a\n"
  pos, chunks = 8, {}
  while pos < len(blob):
    (size,), kind = struct.unpack(">I", blob[pos : pos + 4]), blob[pos + 4 : pos + 8]
    chunks.setdefault(kind, []).append(blob[pos + 8 : pos + 8 + size])
    pos += 12 + size
  width, height, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", chunks[b"IHDR"][0])
  assert depth == 8 and color in (2, 6) and interlace == 0
  channels = 3 if color == 2 else 4
  raw = np.frombuffer(zlib.decompress(b"".join(chunks[b"IDAT"])), np.uint8)
  rows = raw.reshape(height, 1 + width * channels)
  image = np.zeros((height, width * channels), np.int32)
  for y in range(height):  # undo the per-row filters (PNG spec, section 9)
    kind, line = rows[y, 0], rows[y, 1:].astype(np.int32)
    above = image[y - 1] if y else np.zeros_like(line)
    if kind in (0, 2):
      image[y] = (line + (above if kind == 2 else 0)) % 256
      continue
    out = np.zeros_like(line)
    for x in range(line.size):
      left = out[x - channels] if x >= channels else 0
      up_left = above[x - channels] if x >= channels else 0
      if kind == 1:
        pred = left
      elif kind == 3:
        pred = (left + above[x]) // 2
      else:  # Paeth
        p = left + above[x] - up_left
        pa, pb, pc = abs(p - left), abs(p - above[x]), abs(p - up_left)
        pred = left if pa <= pb and pa <= pc else (above[x] if pb <= pc else up_left)
      out[x] = (line[x] + pred) % 256
    image[y] = out
  return image.reshape(height, width, channels)[..., :3].astype(np.uint8)


@pytest.mark.mjx
@pytest.mark.skipif(CHROMIUM is None, reason=NO_CHROMIUM)
def test_html_viewer_draws_in_a_headless_browser(hopper, tmp_path):
  env, frames = hopper
  page = tmp_path / "hopper.html"
  render.save_html(str(page), env.sys, frames, env.dt, "hopper")
  url = f"file://{page}#frame=2&paused"
  dom = _chromium(tmp_path, url, "--dump-dom")
  assert dom.returncode == 0, dom.stderr[-2000:]
  assert "Uncaught" not in dom.stderr, dom.stderr[-2000:]
  assert "data-error" not in dom.stdout
  assert 'data-drawn-geoms="4"' in dom.stdout and 'data-frame="2"' in dom.stdout
  shot = tmp_path / "hopper.png"
  done = _chromium(tmp_path, url, f"--screenshot={shot}")
  assert done.returncode == 0 and shot.exists(), done.stderr[-2000:]
  assert "Uncaught" not in done.stderr, done.stderr[-2000:]
  image = _read_png(shot)
  assert image.shape[:2] == (480, 640)
  assert image.reshape(-1, 3).std(axis=0).min() > 10  # not a blank page
  # The hopper's capsules are brax's brown (0.4, 0.33, 0.26), shaded: red > green > blue.
  r, g, b = (image[..., i].astype(int) for i in range(3))
  brown = (r - b > 25) & (r > g) & (g > b)
  assert brown.mean() > 0.005, f"only {brown.mean():.4f} of the pixels show the robot"


_VIDEO_SCRIPT = """
import json, sys
import numpy as np
from tpo_jax import render
render.select_gl_backend()  # before mujoco is imported
import mujoco
from etils import epath
model = mujoco.MjModel.from_xml_path(str(epath.resource_path("brax") / "envs/assets/hopper.xml"))
frames = render.Frames(**dict(np.load(sys.argv[1])))
print(json.dumps(render.write_video(sys.argv[2], model, frames, float(sys.argv[3]), 160, 120)))
"""


@pytest.mark.mjx
def test_gif_video_of_the_episode(hopper, tmp_path):
  pytest.importorskip("PIL", reason="writing a GIF needs Pillow")
  backend = render.find_gl_backend()
  if backend is None:
    pytest.skip(f"no offscreen GL context here: {render.NO_GL_HELP}")
  env, frames = hopper
  npz, gif = tmp_path / "frames.npz", tmp_path / "hopper.gif"
  np.savez(npz, qpos=frames.qpos, qvel=frames.qvel, pos=frames.pos, rot=frames.rot)
  # A fresh process: MuJoCo picks its GL backend once, at import, and this one imported it.
  done = subprocess.run(
    [sys.executable, "-c", _VIDEO_SCRIPT, str(npz), str(gif), str(env.dt)],
    capture_output=True,
    text=True,
    timeout=300,
    env={**os.environ, "MUJOCO_GL": backend},
  )
  assert done.returncode == 0, done.stderr[-2000:]
  info = json.loads(done.stdout.strip().splitlines()[-1])
  from PIL import Image

  video = Image.open(gif)
  assert video.n_frames == info["frames"] == len(range(0, frames.num_frames, 4))  # ~30 of 125 fps
  assert video.size == (160, 120)
  assert np.asarray(video.convert("RGB")).std() > 10


def test_fixed_sigma_actor_is_the_mean_plus_common_noise(point_run):
  """fixed_sigma_actor: mean + sigma * N(0, 1) from the key, whatever the policy's own std; at
  sigma 0 it is the mean actor."""
  one = agent.load_agent(point_run)
  obs = jax.random.normal(jax.random.PRNGKey(1), (5, int(one.meta["observation_size"])))
  key = jax.random.PRNGKey(2)
  mean, std = one.networks.policy(one.params, obs)
  noisy = agent.fixed_sigma_actor(one.networks, one.params, 0.3)(key, obs, None)[0]
  np.testing.assert_allclose(noisy, mean + 0.3 * jax.random.normal(key, mean.shape), rtol=1e-6)
  assert not np.allclose(std, 0.3)  # the policy's own std plays no part
  still = agent.fixed_sigma_actor(one.networks, one.params, 0.0)(key, obs, None)[0]
  np.testing.assert_array_equal(
    still, agent.mean_actor(one.networks, one.params)(key, obs, None)[0]
  )
