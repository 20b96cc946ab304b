"""Pictures of one episode: a self-contained HTML viewer, and GIF/MP4 videos rendered by MuJoCo.

HTML. brax's own page (`brax.io.html.render(sys, states)`) is a template that loads three.js,
its addons, lil-gui, pako and brax's viewer modules from CDNs (unpkg, jsdelivr); brax ships its
four viewer modules but not three.js, so that page draws nothing offline. Here the scene is still
brax's (`brax.io.json.dumps`: every geom, its link, local pose, size and colour) and the motion is
the recorded link poses, but the player is a small Canvas-2D viewer inlined in the page: no
network, no WebGL, no GL on the machine that writes it or the one that opens it (a headless
browser included). `viewer="brax"` writes brax's page instead, for a browser that is online.

Videos. Each frame is a real MuJoCo render (`mujoco.Renderer`) of the recorded qpos/qvel, which
needs an offscreen OpenGL context: MUJOCO_GL=egl (GPU machines; Mesa's EGL works on CPU too) or
osmesa. MuJoCo reads MUJOCO_GL once, when `mujoco` is imported, so `select_gl_backend` probes the
candidates in subprocesses and must run before anything imports mujoco (brax does).

Letters: T frames, L links (bodies but the world), Q = nq, V = nv.
"""

from __future__ import annotations

import functools
import html as html_lib
import importlib.resources
import json
import os
import shutil
import subprocess
import sys
import warnings
from typing import Any

import jax
import numpy as np
from flax import struct

VIEWERS = ("canvas", "brax")
VIDEO_FORMATS = (".gif", ".mp4")
GL_BACKENDS = ("egl", "osmesa")  # offscreen contexts, tried in this order when MUJOCO_GL is unset
VIDEO_FPS = 30  # frames are subsampled to about this rate; playback stays real time

NO_GL_HELP = (
  "on a GPU machine set MUJOCO_GL=egl (the NVIDIA driver provides EGL); on a CPU-only machine "
  "either `apt-get install -y libegl1 libegl-mesa0` and MUJOCO_GL=egl, or "
  "`apt-get install -y libosmesa6` and MUJOCO_GL=osmesa. The HTML viewer (--render out.html) "
  "needs no GL."
)


class RenderError(RuntimeError):
  """A picture that cannot be made here; the message is one line for the user."""


@struct.dataclass
class Frames:
  """What a picture needs of each recorded state (batched states carry a leading axis more)."""

  qpos: jax.Array  # [T, Q] generalised positions (for MuJoCo's renderer)
  qvel: jax.Array  # [T, V]
  pos: jax.Array  # [T, L, 3] link positions (for the HTML viewer)
  rot: jax.Array  # [T, L, 4] link orientations, quaternions (w, x, y, z)

  @property
  def num_frames(self) -> int:
    return int(self.pos.shape[0])


def can_render(env) -> bool:
  """Whether `env` has a MuJoCo model to draw (the MJX tasks do; the tiny point env does not)."""
  return hasattr(env, "sys") and hasattr(env.sys, "mj_model")


def frame_of(env_state) -> Frames:
  """The drawable part of an `EnvState` of an MJX task (jit-safe, any batch shape)."""
  ps = env_state.core.pipeline_state
  return Frames(qpos=ps.q, qvel=ps.qd, pos=ps.x.pos, rot=ps.x.rot)


# ------------------------------------------------------------------------------------------------
# HTML.


def _brax_states(frames: Frames) -> list:
  """brax's serialisers read `state.x.pos` / `state.x.rot` ([L, 3] / [L, 4]) of each state."""
  from types import SimpleNamespace

  from brax.base import Transform

  pos, rot = np.asarray(frames.pos), np.asarray(frames.rot)
  return [SimpleNamespace(x=Transform(pos=pos[t], rot=rot[t])) for t in range(pos.shape[0])]


def _rounded(tree: Any, digits: int) -> Any:
  if isinstance(tree, dict):
    return {k: _rounded(v, digits) for k, v in tree.items()}
  if isinstance(tree, list):
    return [_rounded(v, digits) for v in tree]
  if isinstance(tree, float):
    return round(tree, digits)
  return tree


def _camera(geoms: dict, pos: np.ndarray) -> dict:
  """A default view that fits the robot at its first frame: side-on, or from above if it is flat.

  The span is the spread of the link origins plus the largest geom; planes are left out.
  """
  sizes = [max(g["size"][:2]) for gs in geoms.values() for g in gs if g["name"] != "Plane"]
  pad = max(sizes, default=0.1)
  low, high = pos[0].min(axis=0) - pad, pos[0].max(axis=0) + pad
  span = float(np.max(high - low))
  flat = (high[2] - low[2]) < 0.35 * max(high[0] - low[0], high[1] - low[1])
  return {
    "distance": float(np.clip(2.2 * span + 0.8, 2.0, 15.0)),
    "elevation": 1.0 if flat else 0.3,  # radians above the horizon
    "target_height": float(0.5 * (low[2] + high[2])),
  }


def html(sys_: Any, frames: Frames, dt: float, title: str = "", viewer: str = "canvas") -> str:
  """A web page that plays `frames` of the system `sys_` (a brax `System`) at `dt` per frame.

  `viewer="canvas"` (default) is self-contained: the page references no URL. `viewer="brax"` is
  brax's own page, which loads its JavaScript from CDNs and so needs a network.
  """
  from brax.io import html as brax_html
  from brax.io import json as brax_json

  if viewer not in VIEWERS:
    raise RenderError(f"unknown viewer {viewer!r}; valid viewers: {', '.join(VIEWERS)}")
  states = _brax_states(frames)
  if viewer == "brax":
    return brax_html.render(sys_, states, height="100vh", colab=False)
  # brax's scene description; its copy of the first pose is dropped for our rounded trajectory.
  scene = _rounded(json.loads(brax_json.dumps(sys_, states[:1]))["geoms"], 5)
  pos, rot = np.asarray(frames.pos, np.float64), np.asarray(frames.rot, np.float64)
  payload = {
    "geoms": scene,
    "frames": {"pos": np.round(pos, 4).tolist(), "rot": np.round(rot, 4).tolist()},
    "dt": float(dt),
    "camera": _camera(scene, pos),
  }
  # JSON inside <script>: only "</" could end the element early.
  data = json.dumps(payload, separators=(",", ":")).replace("</", "<\\/")
  heading = html_lib.escape(title or "episode")
  return (
    _PAGE.replace("__TITLE__", heading).replace("__DATA__", data).replace("__SCRIPT__", viewer_js())
  )


def save_html(
  path: str, sys_: Any, frames: Frames, dt: float, title: str = "", viewer: str = "canvas"
) -> str:
  page = html(sys_, frames, dt, title, viewer)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, "w") as f:
    f.write(page)
  return path


# ------------------------------------------------------------------------------------------------
# Offscreen GL and videos.

_GL_PROBE = """
import mujoco
model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=".1"/></worldbody></mujoco>')
renderer = mujoco.Renderer(model, 16, 16)
renderer.update_scene(mujoco.MjData(model))
renderer.render()
renderer.close()
print("ok")
"""


def _gl_works(backend: str, timeout: float = 120.0) -> bool:
  env = {**os.environ, "MUJOCO_GL": backend}
  if backend in GL_BACKENDS:
    env["PYOPENGL_PLATFORM"] = backend
  try:
    done = subprocess.run(
      [sys.executable, "-c", _GL_PROBE], env=env, capture_output=True, text=True, timeout=timeout
    )
  except subprocess.TimeoutExpired:
    return False
  return done.returncode == 0 and "ok" in done.stdout


def find_gl_backend(candidates: tuple[str, ...] | None = None) -> str | None:
  """The first MUJOCO_GL value under which MuJoCo renders offscreen here, or None.

  Probes in subprocesses (a failed GL load cannot be undone in-process). Without `candidates`:
  $MUJOCO_GL alone if it is set, else egl then osmesa.
  """
  if candidates is None:
    wanted = os.environ.get("MUJOCO_GL", "").strip().lower()
    candidates = (wanted,) if wanted else GL_BACKENDS
  for backend in candidates:
    if _gl_works(backend):
      return backend
  return None


def select_gl_backend() -> str:
  """Finds an offscreen backend and sets MUJOCO_GL to it; call before mujoco is imported."""
  tried = os.environ.get("MUJOCO_GL") or " and ".join(f"MUJOCO_GL={b}" for b in GL_BACKENDS)
  if "mujoco" in sys.modules and not os.environ.get("MUJOCO_GL"):
    raise RenderError(
      "mujoco was imported before a GL backend was chosen; set MUJOCO_GL=egl "
      "or MUJOCO_GL=osmesa before starting Python"
    )
  backend = find_gl_backend()
  if backend is None:
    raise RenderError(f"no offscreen OpenGL context found for MuJoCo (tried {tried}): {NO_GL_HELP}")
  os.environ["MUJOCO_GL"] = backend
  if backend in GL_BACKENDS:
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
  return backend


def check_video_path(path: str) -> str:
  """The video format of `path` ('.gif' or '.mp4'); refuses others and missing writers early."""
  ext = os.path.splitext(path)[1].lower()
  if ext not in VIDEO_FORMATS:
    raise RenderError(f"video {path}: unknown format {ext or '(none)'}; use .gif or .mp4")
  if ext == ".gif":
    try:
      import PIL  # noqa: F401
    except ImportError:
      raise RenderError("writing .gif needs Pillow: pip install pillow") from None
  elif _mp4_writer() is None:
    raise RenderError(
      "writing .mp4 needs imageio with ffmpeg (pip install 'imageio[ffmpeg]') "
      "or an ffmpeg binary on PATH; or write a .gif"
    )
  return ext


def _mp4_writer() -> str | None:
  try:
    import imageio.v2  # noqa: F401
    import imageio_ffmpeg  # noqa: F401

    return "imageio"
  except ImportError:
    return "ffmpeg" if shutil.which("ffmpeg") else None


def render_frames(
  model: Any, frames: Frames, width: int = 640, height: int = 480, stride: int = 1
) -> list[np.ndarray]:
  """MuJoCo renders (RGB uint8 [height, width, 3]) of every `stride`-th frame.

  The camera tracks the first body below the world from the side, slightly above.
  """
  import mujoco

  model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
  model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
  data = mujoco.MjData(model)
  camera = mujoco.MjvCamera()
  mujoco.mjv_defaultFreeCamera(model, camera)
  camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
  camera.trackbodyid = 1 if model.nbody > 1 else 0
  camera.azimuth, camera.elevation = 90.0, -15.0
  qpos, qvel = np.asarray(frames.qpos), np.asarray(frames.qvel)
  data.qpos[:], data.qvel[:] = qpos[0], qvel[0]
  mujoco.mj_forward(model, data)
  body_span = np.ptp(data.xpos[1:], axis=0).max() if model.nbody > 2 else 1.0
  camera.distance = float(np.clip(2.2 * body_span + 0.8, 2.0, 12.0))
  renderer = mujoco.Renderer(model, height, width)
  images = []
  try:
    for t in range(0, qpos.shape[0], stride):
      data.qpos[:], data.qvel[:] = qpos[t], qvel[t]
      mujoco.mj_forward(model, data)
      renderer.update_scene(data, camera)
      images.append(renderer.render().copy())
  finally:
    renderer.close()  # explicitly: at interpreter exit the GL library may already be gone
  return images


def write_video(
  path: str, model: Any, frames: Frames, dt: float, width: int = 640, height: int = 480
) -> dict:
  """Writes a .gif (Pillow) or .mp4 (imageio-ffmpeg or ffmpeg) of `frames` in real time.

  Needs an offscreen GL context (see `select_gl_backend`). Returns what was written.
  """
  ext = check_video_path(path)
  dt = float(dt)  # brax's env.dt is a JAX scalar
  width, height = width - width % 2, height - height % 2  # H.264 wants even sizes
  stride = max(1, round(1.0 / (dt * VIDEO_FPS)))
  fps = 1.0 / (dt * stride)
  images = render_frames(model, frames, width, height, stride)
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  if ext == ".gif":
    from PIL import Image

    pictures = [Image.fromarray(image) for image in images]
    # GIF delays are in 10 ms units; the nearest one keeps playback close to real time.
    pictures[0].save(
      path,
      save_all=True,
      append_images=pictures[1:],
      loop=0,
      duration=max(20, 10 * round(100.0 / fps)),
    )
  elif _mp4_writer() == "imageio":
    import imageio.v2 as imageio

    with warnings.catch_warnings():  # JAX warns on any fork; ffmpeg's is a fork-exec
      warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
      with imageio.get_writer(path, fps=fps, macro_block_size=1) as writer:
        for image in images:
          writer.append_data(image)
  else:
    command = [
      "ffmpeg",
      "-y",
      "-loglevel",
      "error",
      "-f",
      "rawvideo",
      "-pix_fmt",
      "rgb24",
      "-s",
      f"{width}x{height}",
      "-r",
      f"{fps:.3f}",
      "-i",
      "-",
      "-pix_fmt",
      "yuv420p",
      "-vcodec",
      "libx264",
      path,
    ]
    done = subprocess.run(command, input=np.stack(images).tobytes(), capture_output=True)
    if done.returncode != 0:
      raise RenderError(
        f"ffmpeg failed writing {path}: "
        f"{done.stderr.decode(errors='replace').strip().splitlines()[-1:]}"
      )
  return {
    "path": os.path.abspath(path),
    "frames": len(images),
    "fps": round(fps, 3),
    "size": [width, height],
    "seconds": round(len(images) / fps, 3),
  }


# ------------------------------------------------------------------------------------------------
# The page. The viewer draws brax's geoms (capsules, spheres, boxes, cylinders, meshes; planes as a
# checkered floor) with a painter's sort, and soft shadows by vertical projection. Drag to orbit,
# wheel to zoom, space to play/pause, arrows to step. URL options: #frame=40&paused.

_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>__TITLE__</title>
<style>
  html, body { margin: 0; height: 100%; overflow: hidden; background: #dfe7ee;
               font: 13px system-ui, sans-serif; }
  #view { display: block; width: 100vw; height: 100vh; cursor: grab; }
  #bar { position: fixed; left: 0; right: 0; bottom: 0; display: flex; gap: 8px;
         align-items: center; padding: 6px 10px; background: rgba(255, 255, 255, 0.8); }
  #bar input[type=range] { flex: 1; }
  #title { position: fixed; left: 10px; top: 8px; color: #234; }
</style>
</head>
<body>
<canvas id="view"></canvas>
<div id="title">__TITLE__</div>
<div id="bar">
  <button id="play" type="button">pause</button>
  <input id="seek" type="range" min="0" value="0" step="1" aria-label="frame">
  <select id="speed" aria-label="speed">
    <option value="0.25">0.25x</option><option value="0.5">0.5x</option>
    <option value="1" selected>1x</option><option value="2">2x</option>
  </select>
  <label><input id="follow" type="checkbox" checked> follow</label>
  <span id="status">loading</span>
</div>
<script type="application/json" id="trajectory">__DATA__</script>
<script>
__SCRIPT__
</script>
</body>
</html>
"""


@functools.cache
def viewer_js() -> str:
  """The viewer's script: package data tpo_jax/assets/viewer.js, as it is inlined in the page."""
  return "\n" + importlib.resources.files("tpo_jax").joinpath("assets/viewer.js").read_text()
