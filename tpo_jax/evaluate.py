"""`python -m tpo_jax.evaluate RUN_OR_CHECKPOINT`: test-time returns of a saved agent, and pictures.

Two actors (--actors), each on the same N fresh episodes (one full episode per env, no
auto-reset):

  policy  the policy mean a = mu_theta(s), as in training's deterministic evaluation;
  search  the TPO tree search (search.py) as the actor, with the saved config's S, K, c_puct and
          prior (--num_simulations / --num_actions override S and K), its rewards at training's
          running reward scale (the checkpoint's reward_stats). At test time the search plays
          its most visited root child (temperature_mode greedy) and puts no Dirichlet noise on
          the root priors (dirichlet_weight 0): both are exploration for training, as in
          AlphaZero's evaluation. --temperature_mode / --dirichlet_weight restore them.

The episodes are, by default, the ones training's own evaluations played: the saved config's
`num_eval_envs` episodes from `eval_seed`, in one batch, so the policy's mean return is the
checkpoint's logged `eval/return` (--episodes N and --seed S ask for others).

Everything comes from the checkpoint folder alone: the saved config (env, sizes, search
settings), the policy and value parameters, and the observation normaliser. A run of vmapped
seeds is evaluated on its first seed, as `agent.load_policy` does. --averaged plays the
parameters' moving average instead, where the run kept one (`policy_average`).

Outputs: a table on stdout, and the same numbers (plus every episode's return and length) as JSON
(--out, default <run>/eval-<step>.json, or eval-<step>-2.json and so on when that exists:
an earlier evaluation is never overwritten). --render writes one episode (the first) as an HTML
viewer that needs no network and no GL; --video as a GIF or MP4 rendered by MuJoCo, which needs
an offscreen GL context (render.py says which).

Exit codes: 0 done; 2 an unusable checkpoint or flag (one line on stderr, nothing run); 3 the
evaluation ran and its JSON is written, but a requested picture could not be made.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import sys
import time
from typing import Any

import jax
import numpy as np

from tpo_jax import agent as agent_lib
from tpo_jax import checkpoint as checkpoint_lib
from tpo_jax import cli, envs
from tpo_jax import config as config_lib
from tpo_jax import render as render_lib
from tpo_jax import rollout as rollout_lib
from tpo_jax import run_dir as run_dir_lib

MODES = ("policy", "search", "both")  # --actors (--mode, its old spelling)
ACTORS = ("policy", "search")
EXIT_BAD_INPUT = 2
EXIT_PICTURE_FAILED = 3

# Test-time search settings that differ from training's; every search setting is a flag.
TEST_TIME_SEARCH = {"temperature_mode": "greedy", "dirichlet_weight": 0.0}

ActFn = agent_lib.ActFn  # (key, env_state [B]) -> action [B, A]
CheckpointError = checkpoint_lib.CheckpointError


Agent = agent_lib.Agent
load_agent = agent_lib.load_agent  # the one checkpoint -> agent loader (shapes checked)
policy_actor = agent_lib.policy_actor  # the policy mean
search_actor = agent_lib.search_actor  # the tree search, at training's reward scale


def _check_env(agent: Agent, env) -> None:
  for key in ("observation_size", "action_size"):
    saved, here = int(agent.meta[key]), int(getattr(env, key))
    if saved != here:
      raise CheckpointError(
        f"checkpoint {agent.checkpoint} was saved with {key} {saved}; env {env.name} has {here}"
      )


# ------------------------------------------------------------------------------------------------
# Actors and the pure evaluation loop.


def search_config(agent: Agent, overrides: dict):
  """The SearchConfig of the saved config with `overrides` (its field names) applied."""
  return config_lib.with_overrides(agent.config, overrides, "the command line").search


def run_episodes(env, act_fn: ActFn, key, num_envs: int, record: bool = False):
  """`rollout.run_episodes` (the one evaluation loop), recording env 0's frames with `record`."""
  return rollout_lib.run_episodes(
    env, act_fn, key, num_envs, render_lib.frame_of if record else None
  )


def batch_key(key, i: int):
  """The key of batch `i`: `key` itself for the first (training's evaluation), then fold_in."""
  return key if i == 0 else jax.random.fold_in(key, i)


def _first(count: int, x) -> Any:
  return x[:count]


def evaluate_actor(
  env, act_fn: ActFn, key, num_episodes: int, batch_size: int, record: bool = False
) -> dict:
  """Runs `num_episodes` episodes in batches of `batch_size` (one compile); host numbers.

  Batch 0 uses `key` itself (so one batch of training's `num_eval_envs` from
  `PRNGKey(eval_seed)` is its evaluation's episodes), batch i > 0 `fold_in(key, i)`; two actors
  given the same key start from the same states.
  """
  run = jax.jit(functools.partial(run_episodes, env, act_fn, num_envs=batch_size, record=record))
  start = time.time()
  compiled = run.lower(key).compile()
  compile_s = time.time() - start
  start = time.time()
  returns, lengths, frames = [], [], None
  for i in range(math.ceil(num_episodes / batch_size)):
    total, length, recorded = jax.device_get(compiled(batch_key(key, i)))
    returns.append(np.asarray(total))
    lengths.append(np.asarray(length))
    if i == 0 and record:
      frames = jax.tree.map(functools.partial(_first, int(length[0]) + 1), recorded)
  returns = np.concatenate(returns)[:num_episodes]
  lengths = np.concatenate(lengths)[:num_episodes]
  return {
    "return_mean": float(np.mean(returns)),
    "return_std": float(np.std(returns)),
    "length_mean": float(np.mean(lengths)),
    "length_std": float(np.std(lengths)),
    "returns": [float(r) for r in returns],
    "lengths": [int(n) for n in lengths],
    "compile_s": round(compile_s, 3),
    "run_s": round(time.time() - start, 3),
    "frames": frames,
  }


# ------------------------------------------------------------------------------------------------
# Command line. Python below only parses, loads, prints and writes files.


_Parser = cli.Parser  # one-line errors; negative numbers parse as values


def _positive(text: str) -> int:
  value = int(text)
  if value < 1:
    raise ValueError(text)
  return value


_positive.__name__ = "positive integer"


def build_parser() -> argparse.ArgumentParser:
  p = _Parser(prog="python -m tpo_jax.evaluate", description=__doc__.split("\n")[0])
  p.add_argument("checkpoint", help="a run folder, its checkpoints/ folder, or one step's folder")
  p.add_argument(
    "--episodes",
    type=_positive,
    default=None,
    help="episodes per actor (default: the saved num_eval_envs, training's evaluation)",
  )
  p.add_argument(
    "--actors", choices=MODES, default=None, help="which actors: policy, search or both (default)"
  )
  p.add_argument(
    "--mode",
    dest="old_mode",
    default=None,
    metavar="ACTORS",
    help="the old spelling of --actors (train's --mode is pair, tpo or ppo)",
  )
  p.add_argument(
    "--out",
    default=None,
    help="results JSON (default <run>/eval-<step>.json; -2, -3, ... when it exists: "
    "never overwritten)",
  )
  p.add_argument(
    "--render",
    default=None,
    metavar="OUT.html",
    help="write the first episode as an HTML viewer (no network, no GL)",
  )
  p.add_argument(
    "--video",
    default=None,
    metavar="OUT.gif|OUT.mp4",
    help="write the first episode as a video (needs offscreen GL)",
  )
  p.add_argument(
    "--render_actor",
    choices=ACTORS,
    default=None,
    help="whose episode to picture (default: policy, or search with --actors search)",
  )
  p.add_argument(
    "--viewer",
    choices=render_lib.VIEWERS,
    default="canvas",
    help="canvas: self-contained (default); brax: brax's page, loads JS from CDNs",
  )
  p.add_argument("--video_size", default="640x480", help="WIDTHxHEIGHT (default 640x480)")
  p.add_argument("--episode_length", type=_positive, default=None, help="(default: saved)")
  p.add_argument(
    "--batch_size", type=_positive, default=None, help="episodes run in parallel (default: all)"
  )
  p.add_argument(
    "--seed",
    type=int,
    default=None,
    help="key of the episodes' initial states (default: the saved eval_seed, training's)",
  )
  p.add_argument(
    "--averaged",
    action="store_true",
    help="play the parameters' moving average (a run trained with --policy_average > 0)",
  )
  p.add_argument(
    "--dry-run",
    action="store_true",
    help="check the flags and the checkpoint and print what would be evaluated; nothing is "
    "compiled or written",
  )
  cli.add_search_flags(p, TEST_TIME_SEARCH, "the saved config's; at test time as shown")
  return p


def _actors_flag(args: argparse.Namespace) -> str:
  """--actors, or --mode (its old spelling, with a note on stderr); train's modes are refused."""
  old = args.old_mode
  if old is None:
    return args.actors or "both"
  if old not in MODES:
    train_modes = ("pair", "tpo", "ppo")
    what = f"{old} is a mode of train (pair, tpo, ppo); " if old in train_modes else ""
    raise config_lib.ConfigError(
      f"--mode {old}: {what}evaluate's --mode is the old spelling of --actors, one of "
      f"{', '.join(MODES)}"
    )
  if args.actors is not None and args.actors != old:
    raise config_lib.ConfigError(f"--mode {old} and --actors {args.actors}: give --actors once")
  print(f"note: --mode {old} is now --actors {old}", file=sys.stderr)
  return old


def _video_size(text: str) -> tuple[int, int]:
  try:
    width, height = (int(v) for v in text.lower().split("x"))
  except ValueError:
    raise config_lib.ConfigError(f"--video_size {text!r} is not WIDTHxHEIGHT") from None
  if not (16 <= width <= 4096 and 16 <= height <= 4096):
    raise config_lib.ConfigError(f"--video_size {text!r} must be between 16 and 4096 a side")
  return width, height


def default_out(run_dir: str, step: int) -> str:
  """`<run>/eval-<step>.json`, or `eval-<step>-<n>.json` with the next free n: an evaluation
  never overwrites an earlier one."""
  path = os.path.join(run_dir, f"eval-{step}.json")
  n = 2
  while os.path.exists(path):
    path = os.path.join(run_dir, f"eval-{step}-{n}.json")
    n += 1
  return path


def _table(results: dict, header: str) -> str:
  lines = [
    header,
    f"{'actor':<8}{'return mean':>13}{'std':>10}{'length mean':>13}{'std':>9}"
    f"{'compile s':>11}{'run s':>9}",
  ]
  for actor in ACTORS:
    if actor in results:
      r = results[actor]
      lines.append(
        f"{actor:<8}{r['return_mean']:>13.2f}{r['return_std']:>10.2f}"
        f"{r['length_mean']:>13.1f}{r['length_std']:>9.1f}{r['compile_s']:>11.1f}"
        f"{r['run_s']:>9.1f}"
      )
  return "\n".join(lines)


def _write_json(path: str, report: dict) -> None:
  """Atomically (run_dir.write_json: a temporary, then a rename): a full disk leaves no partial
  or empty file."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  run_dir_lib.write_json(path, report)


# The steps of `main`, in order. Each picture that cannot be made is one "what: why" line in
# `failed` (stderr now, the JSON's pictures.errors later) and turns the exit code to 3.


@dataclasses.dataclass
class _Request:
  """What the command line asks for, checked before anything compiles."""

  args: argparse.Namespace  # its --render / --video become None when that picture cannot be made
  video_size: tuple[int, int]  # (width, height)
  directory: str  # the checkpoints/ folder
  step: int
  meta: dict  # the step's saved metadata (config, sizes)
  actors: tuple[str, ...]  # in ACTORS order
  render_actor: str

  @property
  def wants_pictures(self) -> bool:
    """Whether a picture (--render or --video) is still asked for."""
    return bool(self.args.render or self.args.video)


def _picture_failed(failed: list[str], what: str, error: Exception) -> None:
  """Records a picture that could not be made in `failed`, and says so in one line on stderr."""
  message = f"{what}: {error}"
  failed.append(message)
  print(f"error: {message}", file=sys.stderr)


def _check_picture_flags(
  args: argparse.Namespace, actors: tuple[str, ...], render_actor: str
) -> None:
  """--render_actor among the evaluated actors, --render a *.html, --video a known format."""
  if render_actor not in actors and (args.render or args.video):
    raise config_lib.ConfigError(
      f"--render_actor {render_actor} is not evaluated with --actors {args.actors}"
    )
  if args.render and not args.render.lower().endswith((".html", ".htm")):
    raise config_lib.ConfigError(
      f"--render {args.render}: the viewer is a web page; name it *.html"
    )
  if args.video:
    render_lib.check_video_path(args.video)


def _read_request(argv: list[str] | None) -> _Request:
  """Parses and checks the flags and reads the checkpoint's meta, with no compile; raises
  ConfigError, CheckpointError or RenderError (exit code 2) on a bad flag or checkpoint."""
  args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
  args.actors = _actors_flag(args)
  video_size = _video_size(args.video_size)
  directory, step, meta = checkpoint_lib.read_meta(args.checkpoint)
  saved = meta["config"]
  # Training's evaluation episodes unless asked otherwise (its logged eval/return).
  if args.episodes is None:
    args.episodes = int(saved.get("num_eval_envs", config_lib.BASE.num_eval_envs))
  if args.seed is None:
    args.seed = int(saved.get("eval_seed", config_lib.BASE.eval_seed))
  actors = ACTORS if args.actors == "both" else (args.actors,)
  render_actor = args.render_actor or actors[0]
  _check_picture_flags(args, actors, render_actor)
  return _Request(args, video_size, directory, step, meta, actors, render_actor)


def _select_gl_backend(args: argparse.Namespace, failed: list[str]) -> None:
  """Picks MuJoCo's offscreen GL backend for --video before brax (MuJoCo reads MUJOCO_GL at
  import); with none, the video is recorded as failed and turned off."""
  try:
    backend = render_lib.select_gl_backend()
    print(f"video: rendering with MUJOCO_GL={backend}")
  except render_lib.RenderError as e:
    _picture_failed(failed, f"--video {args.video}", e)
    args.video = None


def _load_agent_and_env(request: _Request) -> tuple[Agent, Any, int]:
  """The saved agent, its env at the episode length asked for (or the saved one) checked against
  the agent's sizes, and that length; raises ConfigError or CheckpointError (exit code 2)."""
  where = os.path.join(request.directory, str(request.step))
  agent = load_agent(where, request.meta, averaged=request.args.averaged)
  cli.silence_import_noise(import_mujoco=agent.config.env in envs.MJX_ENVS)
  episode_length = request.args.episode_length or agent.config.episode_length
  c = agent.config
  env = envs.load(c.env, episode_length, (c.solver_iterations, c.solver_ls_iterations))
  _check_env(agent, env)
  return agent, env, episode_length


def _build_actors(agent: Agent, env, request: _Request) -> tuple[dict[str, ActFn], Any]:
  """The act functions of the requested actors by name, and the search's SearchConfig (at test
  time, with the flags' overrides) or None without the search; raises ConfigError on a bad flag."""
  act_fns, search = {}, None
  if "policy" in request.actors:
    act_fns["policy"] = policy_actor(agent)
  if "search" in request.actors:
    search = search_config(agent, cli.search_overrides(request.args, TEST_TIME_SEARCH))
    act_fns["search"] = search_actor(agent, env, search)
  return act_fns, search


def _drop_pictures(args: argparse.Namespace, env, failed: list[str]) -> None:
  """For an env with no MuJoCo model: each requested picture recorded as failed, then turned off."""
  for flag, path in (("--render", args.render), ("--video", args.video)):
    if path:
      _picture_failed(
        failed,
        f"{flag} {path}",
        render_lib.RenderError(
          f"env {env.name} has no MuJoCo model to draw (only the MJX tasks render)"
        ),
      )
  args.render = args.video = None


def _report_header(
  request: _Request, agent: Agent, env, episode_length: int, batch_size: int, search
) -> dict:
  """The JSON's settings: checkpoint, env, episodes, seed, device, and the search's config."""
  args = request.args
  report = {
    "checkpoint": agent.checkpoint,
    "step": agent.step,
    "env": env.name,
    "episodes": args.episodes,
    "episode_length": episode_length,
    "seed": args.seed,
    "training_episodes": training_episodes(request, episode_length, batch_size),
    "averaged": args.averaged,
    "batch_size": batch_size,
    "device": str(jax.devices()[0].platform),
  }
  if search is not None:
    report["search_config"] = dataclasses.asdict(search)
  return report


def _run_actors(env, act_fns: dict[str, ActFn], request: _Request, batch_size: int, report: dict):
  """Each requested actor on the same episodes (one key), its numbers added to `report` under its
  name (after `report["pictured"]` for the pictured actor); returns its episode's frames or None."""
  args = request.args
  key = jax.random.PRNGKey(args.seed)
  frames = None
  for actor in request.actors:
    record = actor == request.render_actor and request.wants_pictures
    result = evaluate_actor(env, act_fns[actor], key, args.episodes, batch_size, record)
    if record:
      frames = result["frames"]
      report["pictured"] = {
        "actor": actor,
        "episode": 0,
        "return": result["returns"][0],
        "length": result["lengths"][0],
      }
    del result["frames"]
    report[actor] = result
  return frames


def _write_results(out: str, report: dict) -> bool:
  """Writes the results JSON; on a full or read-only disk, one line on stderr, no file, False."""
  try:
    _write_json(out, report)
  except OSError as e:
    print(f"error: cannot write {out}: {e.strerror or e}", file=sys.stderr)
    return False
  return True


def _save_viewer(
  pictures: dict, args: argparse.Namespace, env, frames, dt: float, title: str
) -> None:
  """Writes the --render HTML viewer, its path in pictures["html"], and says where."""
  pictures["html"] = render_lib.save_html(args.render, env.sys, frames, dt, title, args.viewer)
  print(f"viewer: {pictures['html']} ({args.viewer}, {frames.num_frames} frames)")


def _save_video(pictures: dict, request: _Request, env, frames, dt: float) -> None:
  """Writes the --video, what render.write_video says of it in pictures["video"], and says where."""
  pictures["video"] = render_lib.write_video(
    request.args.video, env.sys.mj_model, frames, dt, *request.video_size
  )
  print(
    f"video: {pictures['video']['path']} ({pictures['video']['frames']} frames at "
    f"{pictures['video']['fps']:.1f} fps)"
  )


def _make_pictures(request: _Request, env, frames, pictured: dict, failed: list[str]) -> dict:
  """The requested pictures of the pictured episode, after the results are written: a picture
  that fails is recorded in `failed` and loses nothing else. Returns what was made."""
  args = request.args
  title = (
    f"{env.name} · {pictured['actor']} · checkpoint {request.step} · return "
    f"{pictured['return']:.1f} over {pictured['length']} steps"
  )
  dt = float(env.dt)
  pictures = {}
  if args.render:
    try:
      _save_viewer(pictures, args, env, frames, dt, title)
    except Exception as e:  # a picture must not lose the results above
      _picture_failed(failed, f"--render {args.render}", e)
  if args.video:
    try:
      _save_video(pictures, request, env, frames, dt)
    except Exception as e:
      _picture_failed(failed, f"--video {args.video}", e)
  return pictures


def training_episodes(request: _Request, episode_length: int, batch_size: int) -> bool:
  """Whether these are the episodes training's evaluations played (its num_eval_envs from
  eval_seed, one batch, its episode length): then the policy's mean is its logged eval/return."""
  saved, args = request.meta["config"], request.args
  return (
    args.episodes == saved.get("num_eval_envs")
    and args.seed == saved.get("eval_seed")
    and batch_size == args.episodes
    and episode_length == saved.get("episode_length")
  )


def _dry_run(request: _Request) -> None:
  """What `main` would evaluate, from the flags and the checkpoint's metadata alone (nothing
  loaded, compiled or written); raises ConfigError for a search flag the saved config refuses."""
  args, saved = request.args, request.meta["config"]
  if "search" in request.actors:
    base = config_lib.from_dict(saved, check=False)
    config_lib.with_overrides(
      base, cli.search_overrides(args, TEST_TIME_SEARCH), "the command line"
    )
  episode_length = args.episode_length or saved.get("episode_length")
  batch_size = min(args.batch_size or args.episodes, args.episodes)
  out = args.out or default_out(os.path.dirname(request.directory), request.step)
  same = training_episodes(request, episode_length, batch_size)
  pictures = [p for p in (args.render, args.video) if p]
  print(
    f"dry run: {saved.get('env')} from {os.path.join(request.directory, str(request.step))}: "
    f"{args.episodes} episodes of up to {episode_length} steps per actor "
    f"({', '.join(request.actors)}), seed {args.seed}"
    + (" (training's evaluation episodes)" if same else "")
    + f"; results -> {out}"
    + (
      f"; pictures ({request.render_actor}'s first episode) -> {', '.join(pictures)}"
      if pictures
      else ""
    )
  )


def main(argv: list[str] | None = None) -> int:
  """The command line (the module's docstring); returns the exit code."""
  failed: list[str] = []  # pictures that could not be made, "what: why"
  cli.silence_import_noise()
  # ---- checks that need no compile: a bad checkpoint or flag stops here with exit code 2 ----
  try:
    request = _read_request(argv)
  except (config_lib.ConfigError, CheckpointError, render_lib.RenderError) as e:
    print(f"error: {e}", file=sys.stderr)
    return EXIT_BAD_INPUT
  args = request.args
  if args.dry_run:
    try:
      _dry_run(request)
    except config_lib.ConfigError as e:
      print(f"error: {e}", file=sys.stderr)
      return EXIT_BAD_INPUT
    return 0
  if args.video:
    _select_gl_backend(args, failed)

  cli.enable_compilation_cache()
  try:
    agent, env, episode_length = _load_agent_and_env(request)
    act_fns, search = _build_actors(agent, env, request)
  except (config_lib.ConfigError, CheckpointError) as e:
    print(f"error: {e}", file=sys.stderr)
    return EXIT_BAD_INPUT
  if request.wants_pictures and not render_lib.can_render(env):
    _drop_pictures(args, env, failed)

  batch_size = min(args.batch_size or args.episodes, args.episodes)
  report = _report_header(request, agent, env, episode_length, batch_size, search)
  print(
    f"evaluating {env.name} from {agent.checkpoint}: {args.episodes} episodes of up to "
    f"{episode_length} steps per actor ({', '.join(request.actors)})",
    flush=True,
  )
  frames = _run_actors(env, act_fns, request, batch_size, report)
  out = args.out or default_out(os.path.dirname(request.directory), request.step)
  header = f"{env.name}, step {request.step}, {args.episodes} episodes, seed {args.seed}"
  if training_episodes(request, episode_length, batch_size):
    header += " (training's evaluation episodes: the policy's return is its logged eval/return)"
  print(_table(report, header))
  if not _write_results(out, report):
    return 1

  # ---- pictures: a failure here leaves the results written and exits with code 3 ----
  pictures = {}
  if frames is not None:
    pictures = _make_pictures(request, env, frames, report["pictured"], failed)
  if pictures or failed:
    report["pictures"] = {**pictures, "errors": failed}
    _write_json(out, report)
  print(f"results: {os.path.abspath(out)}")
  return EXIT_PICTURE_FAILED if failed else 0


if __name__ == "__main__":
  sys.exit(main())
