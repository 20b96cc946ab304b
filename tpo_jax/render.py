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

import html as html_lib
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
    "needs no GL.")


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
  return (_PAGE.replace("__TITLE__", heading).replace("__DATA__", data)
          .replace("__SCRIPT__", _VIEWER_JS))


def save_html(path: str, sys_: Any, frames: Frames, dt: float, title: str = "",
              viewer: str = "canvas") -> str:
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
    done = subprocess.run([sys.executable, "-c", _GL_PROBE], env=env, capture_output=True,
                          text=True, timeout=timeout)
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
    raise RenderError("mujoco was imported before a GL backend was chosen; set MUJOCO_GL=egl "
                      "or MUJOCO_GL=osmesa before starting Python")
  backend = find_gl_backend()
  if backend is None:
    raise RenderError(f"no offscreen OpenGL context found for MuJoCo (tried {tried}): "
                      f"{NO_GL_HELP}")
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
    raise RenderError("writing .mp4 needs imageio with ffmpeg (pip install 'imageio[ffmpeg]') "
                      "or an ffmpeg binary on PATH; or write a .gif")
  return ext


def _mp4_writer() -> str | None:
  try:
    import imageio.v2  # noqa: F401
    import imageio_ffmpeg  # noqa: F401

    return "imageio"
  except ImportError:
    return "ffmpeg" if shutil.which("ffmpeg") else None


def render_frames(model: Any, frames: Frames, width: int = 640, height: int = 480,
                  stride: int = 1) -> list[np.ndarray]:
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


def write_video(path: str, model: Any, frames: Frames, dt: float, width: int = 640,
                height: int = 480) -> dict:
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
    pictures[0].save(path, save_all=True, append_images=pictures[1:], loop=0,
                     duration=max(20, 10 * round(100.0 / fps)))
  elif _mp4_writer() == "imageio":
    import imageio.v2 as imageio

    with warnings.catch_warnings():  # JAX warns on any fork; ffmpeg's is a fork-exec
      warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
      with imageio.get_writer(path, fps=fps, macro_block_size=1) as writer:
        for image in images:
          writer.append_data(image)
  else:
    command = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
               "-s", f"{width}x{height}", "-r", f"{fps:.3f}", "-i", "-", "-pix_fmt", "yuv420p",
               "-vcodec", "libx264", path]
    done = subprocess.run(command, input=np.stack(images).tobytes(), capture_output=True)
    if done.returncode != 0:
      raise RenderError(f"ffmpeg failed writing {path}: "
                        f"{done.stderr.decode(errors='replace').strip().splitlines()[-1:]}")
  return {"path": os.path.abspath(path), "frames": len(images), "fps": round(fps, 3),
          "size": [width, height], "seconds": round(len(images) / fps, 3)}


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

_VIEWER_JS = r"""
(function () {
  "use strict";
  const body = document.body;
  const status = document.getElementById("status");
  window.addEventListener("error", function (e) {
    body.dataset.error = String(e.message);
    status.textContent = "error: " + e.message;
  });
  const data = JSON.parse(document.getElementById("trajectory").textContent);
  const canvas = document.getElementById("view");
  const ctx = canvas.getContext("2d");
  const numFrames = data.frames.pos.length;
  const dt = data.dt;
  const geoms = [];
  Object.values(data.geoms).forEach(function (list) {
    list.forEach(function (g) { geoms.push(g); });
  });
  const planes = geoms.filter(function (g) { return g.name === "Plane" && g.link_idx < 0; });
  const solids = geoms.filter(function (g) {
    return g.name !== "Plane" && g.name !== "HeightMap";
  });

  // -- vectors and quaternions (w, x, y, z) -----------------------------------------------
  const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                           a[0] * b[1] - a[1] * b[0]];
  const unit = (a) => mul(a, 1 / Math.max(Math.hypot(a[0], a[1], a[2]), 1e-12));
  function qmul(a, b) {
    return [a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]];
  }
  function qrot(q, v) {
    const u = [q[1], q[2], q[3]];
    const t = mul(cross(u, v), 2);
    return add(add(v, mul(t, q[0])), cross(u, t));
  }
  function pose(g, f) {
    const gp = g.pos || [0, 0, 0], gq = g.rot || [1, 0, 0, 0];
    if (g.link_idx < 0) return [gp, gq];
    const lp = data.frames.pos[f][g.link_idx], lq = data.frames.rot[f][g.link_idx];
    return [add(lp, qrot(lq, gp)), qmul(lq, gq)];
  }

  // -- camera -----------------------------------------------------------------------------
  const cam = { az: -Math.PI / 2, el: data.camera.elevation, dist: data.camera.distance,
                follow: true };
  const NEAR = 0.05, FOV = 45 * Math.PI / 180;
  const groundZ = planes.length ? planes[0].pos[2] : 0;
  let W = 1, H = 1, F = 1;
  function target(f) {
    const p = data.frames.pos[cam.follow ? f : 0][0];
    return [p[0], p[1], data.camera.target_height];
  }
  function basis(f) {
    const t = target(f);
    const ce = Math.cos(cam.el);
    const eye = add(t, mul([ce * Math.cos(cam.az), ce * Math.sin(cam.az), Math.sin(cam.el)],
                           cam.dist));
    const fwd = unit(sub(t, eye));
    const right = unit(cross(fwd, [0, 0, 1]));
    return { eye: eye, f: fwd, r: right, u: cross(right, fwd), t: t };
  }
  function project(p, B) {
    const c = sub(p, B.eye);
    const z = dot(c, B.f);
    if (z < NEAR) return null;
    return [W / 2 + F * dot(c, B.r) / z, H / 2 - F * dot(c, B.u) / z, z];
  }

  // -- colours ----------------------------------------------------------------------------
  const LIGHT = unit([-0.35, -0.6, 1.0]);
  function rgb(c, k, alpha) {
    const v = [0, 1, 2].map(function (i) {
      return Math.round(255 * Math.min(1, Math.max(0, c[i] * k)));
    });
    return "rgba(" + v[0] + "," + v[1] + "," + v[2] + "," + (alpha === undefined ? 1 : alpha) + ")";
  }
  function polygon(points) {
    ctx.beginPath();
    ctx.moveTo(points[0][0], points[0][1]);
    for (let i = 1; i < points.length; i++) ctx.lineTo(points[i][0], points[i][1]);
    ctx.closePath();
  }

  // -- floor and shadows ------------------------------------------------------------------
  function drawFloor(B) {
    const sky = ctx.createLinearGradient(0, 0, 0, H);
    sky.addColorStop(0, "#b9cfe4");
    sky.addColorStop(1, "#eef3f7");
    ctx.fillStyle = sky;
    ctx.fillRect(0, 0, W, H);
    if (!planes.length) return;
    const half = planes[0].size[0] > 0 ? planes[0].size[0] : 1e9;
    const R = 14, cx = Math.floor(B.t[0]), cy = Math.floor(B.t[1]);
    for (let i = cx - R; i < cx + R; i++) {
      for (let j = cy - R; j < cy + R; j++) {
        if (Math.abs(i + 0.5) > half || Math.abs(j + 0.5) > half) continue;
        const corners = [[i, j], [i + 1, j], [i + 1, j + 1], [i, j + 1]].map(function (c) {
          return project([c[0], c[1], groundZ], B);
        });
        if (corners.some(function (c) { return c === null; })) continue;
        const far = Math.min(1, Math.hypot(i + 0.5 - B.t[0], j + 0.5 - B.t[1]) / R);
        const shade = ((i + j) & 1 ? 0.60 : 0.53) * (1 - 0.5 * far) + 0.45 * far;
        polygon(corners);
        ctx.fillStyle = rgb([1, 1, 1], shade);
        ctx.fill();
      }
    }
  }
  function onGround(p) { return [p[0], p[1], groundZ]; }

  // -- solids -----------------------------------------------------------------------------
  function segment(a, b, width, style, cap) {
    ctx.lineCap = cap;
    ctx.strokeStyle = style;
    ctx.fillStyle = style;
    if (Math.hypot(b[0] - a[0], b[1] - a[1]) < 0.5 && cap === "round") {
      ctx.beginPath();
      ctx.arc(a[0], a[1], width / 2, 0, 2 * Math.PI);
      ctx.fill();
      return;
    }
    ctx.lineWidth = width;
    ctx.beginPath();
    ctx.moveTo(a[0], a[1]);
    ctx.lineTo(b[0], b[1]);
    ctx.stroke();
  }
  function boxFaces(g, p, q) {
    const s = g.size;
    const corner = (x, y, z) => add(p, qrot(q, [x * s[0], y * s[1], z * s[2]]));
    const faces = [];
    [[0, 1], [0, -1], [1, 1], [1, -1], [2, 1], [2, -1]].forEach(function (axisSign) {
      const axis = axisSign[0], sign = axisSign[1];
      const quad = [[-1, -1], [1, -1], [1, 1], [-1, 1]].map(function (uv) {
        const c = [0, 0, 0];
        c[axis] = sign;
        c[(axis + 1) % 3] = uv[0] * sign;
        c[(axis + 2) % 3] = uv[1];
        return corner(c[0], c[1], c[2]);
      });
      const n = [0, 0, 0];
      n[axis] = sign;
      faces.push({ quad: quad, normal: qrot(q, n) });
    });
    return faces;
  }
  function meshFaces(g, p, q) {
    const verts = g.vert.map(function (v) { return add(p, qrot(q, v)); });
    return g.face.map(function (f) {
      const quad = [verts[f[0]], verts[f[1]], verts[f[2]]];
      return { quad: quad, normal: unit(cross(sub(quad[1], quad[0]), sub(quad[2], quad[0]))) };
    });
  }
  // Each geom becomes items {depth, shadow(), draw()}; items are drawn far to near.
  function items(f, B) {
    const out = [];
    solids.forEach(function (g) {
      const pq = pose(g, f), p = pq[0], q = pq[1], c = g.rgba;
      if (g.name === "Capsule" || g.name === "Cylinder") {
        const r = g.size[0], h = g.size[1];
        const a3 = add(p, qrot(q, [0, 0, h])), b3 = add(p, qrot(q, [0, 0, -h]));
        const a = project(a3, B), b = project(b3, B), ga = project(onGround(a3), B),
              gb = project(onGround(b3), B);
        if (!a || !b) return;
        const cap = g.name === "Capsule" ? "round" : "butt";
        const w = 2 * r * F / ((a[2] + b[2]) / 2);
        let nx = -(b[1] - a[1]), ny = b[0] - a[0];
        const len = Math.max(Math.hypot(nx, ny), 1e-9);
        nx /= len; ny /= len;
        if (ny > 0) { nx = -nx; ny = -ny; }
        const o = 0.17 * w;
        out.push({
          depth: (a[2] + b[2]) / 2,
          shadow: function () {
            if (!ga || !gb) return;
            segment(ga, gb, 2 * r * F / ((ga[2] + gb[2]) / 2), "rgba(0,0,0,0.22)", cap);
          },
          draw: function () {
            segment(a, b, w, rgb(c, 0.55), cap);
            segment(a, b, 0.8 * w, rgb(c, 0.9), cap);
            segment([a[0] + o * nx, a[1] + o * ny], [b[0] + o * nx, b[1] + o * ny], 0.3 * w,
                    rgb(c, 1.25, 0.8), cap);
          },
        });
      } else if (g.name === "Sphere") {
        const s = project(p, B), gs = project(onGround(p), B);
        if (!s) return;
        const r = g.size[0] * F / s[2];
        out.push({
          depth: s[2],
          shadow: function () {
            if (!gs) return;
            ctx.fillStyle = "rgba(0,0,0,0.22)";
            ctx.beginPath();
            ctx.ellipse(gs[0], gs[1], g.size[0] * F / gs[2], 0.45 * g.size[0] * F / gs[2], 0, 0,
                        2 * Math.PI);
            ctx.fill();
          },
          draw: function () {
            const grad = ctx.createRadialGradient(s[0] - 0.35 * r, s[1] - 0.35 * r, 0.1 * r,
                                                  s[0], s[1], r);
            grad.addColorStop(0, rgb(c, 1.3));
            grad.addColorStop(1, rgb(c, 0.55));
            ctx.fillStyle = grad;
            ctx.beginPath();
            ctx.arc(s[0], s[1], r, 0, 2 * Math.PI);
            ctx.fill();
          },
        });
      } else if (g.name === "Box" || g.name === "Mesh") {
        const faces = g.name === "Box" ? boxFaces(g, p, q) : meshFaces(g, p, q);
        const center = project(p, B);
        if (!center) return;
        const visible = [], shadows = [];
        faces.forEach(function (face) {
          const pts = face.quad.map(function (v) { return project(v, B); });
          const flat = face.quad.map(function (v) { return project(onGround(v), B); });
          if (flat.every(function (v) { return v; })) shadows.push(flat);
          if (pts.some(function (v) { return !v; })) return;
          if (dot(face.normal, sub(face.quad[0], B.eye)) >= 0) return;
          const depth = pts.reduce(function (s, v) { return s + v[2]; }, 0) / pts.length;
          const k = 0.5 + 0.6 * Math.max(0, dot(face.normal, LIGHT));
          visible.push({ pts: pts, depth: depth, k: k });
        });
        visible.sort(function (x, y) { return y.depth - x.depth; });
        out.push({
          depth: center[2],
          shadow: function () {
            ctx.fillStyle = "rgba(0,0,0,0.22)";
            ctx.beginPath();
            shadows.forEach(function (pts) {
              ctx.moveTo(pts[0][0], pts[0][1]);
              for (let i = 1; i < pts.length; i++) ctx.lineTo(pts[i][0], pts[i][1]);
              ctx.closePath();
            });
            ctx.fill("nonzero");
          },
          draw: function () {
            visible.forEach(function (v) {
              polygon(v.pts);
              ctx.fillStyle = rgb(c, v.k);
              ctx.fill();
            });
          },
        });
      }
    });
    return out;
  }

  // -- playback ---------------------------------------------------------------------------
  const seek = document.getElementById("seek");
  const playButton = document.getElementById("play");
  seek.max = String(numFrames - 1);
  const options = new URLSearchParams(location.hash.slice(1));
  let frame = Math.min(numFrames - 1, Math.max(0, parseInt(options.get("frame") || "0", 10) || 0));
  let playing = !options.has("paused");
  let speed = 1, last = null, clock = 0, dirty = true;

  function resize() {
    const ratio = window.devicePixelRatio || 1;
    W = canvas.clientWidth;
    H = canvas.clientHeight;
    canvas.width = Math.round(W * ratio);
    canvas.height = Math.round(H * ratio);
    ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    F = H / (2 * Math.tan(FOV / 2));
    dirty = true;
  }
  function draw() {
    const B = basis(frame);
    drawFloor(B);
    const list = items(frame, B);
    list.forEach(function (it) { it.shadow(); });
    list.sort(function (x, y) { return y.depth - x.depth; });
    list.forEach(function (it) { it.draw(); });
    seek.value = String(frame);
    playButton.textContent = playing ? "pause" : "play";
    status.textContent = "frame " + (frame + 1) + "/" + numFrames + "  t = " +
        (frame * dt).toFixed(2) + " s";
    body.dataset.frame = String(frame);
    body.dataset.drawnGeoms = String(list.length);
  }
  function tick(now) {
    if (playing && last !== null) {
      clock += Math.min(0.25, (now - last) / 1000) * speed;
      const steps = Math.floor(clock / dt);
      if (steps > 0) {
        clock -= steps * dt;
        frame = (frame + steps) % numFrames;
        dirty = true;
      }
    }
    last = now;
    if (dirty) {
      dirty = false;
      draw();
    }
    requestAnimationFrame(tick);
  }

  playButton.addEventListener("click", function () { playing = !playing; dirty = true; });
  seek.addEventListener("input", function () { frame = parseInt(seek.value, 10); dirty = true; });
  document.getElementById("speed").addEventListener("change", function (e) {
    speed = parseFloat(e.target.value);
  });
  document.getElementById("follow").addEventListener("change", function (e) {
    cam.follow = e.target.checked;
    dirty = true;
  });
  window.addEventListener("keydown", function (e) {
    if (e.key === " ") {
      playing = !playing;
      e.preventDefault();
    } else if (e.key === "ArrowRight" || e.key === "ArrowLeft") {
      frame = (frame + (e.key === "ArrowRight" ? 1 : numFrames - 1)) % numFrames;
      playing = false;
    } else {
      return;
    }
    dirty = true;
  });
  let drag = null;
  canvas.addEventListener("pointerdown", function (e) {
    drag = [e.clientX, e.clientY];
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointerup", function () { drag = null; });
  canvas.addEventListener("pointermove", function (e) {
    if (!drag) return;
    cam.az -= 0.008 * (e.clientX - drag[0]);
    cam.el = Math.min(1.5, Math.max(-0.1, cam.el + 0.008 * (e.clientY - drag[1])));
    drag = [e.clientX, e.clientY];
    dirty = true;
  });
  canvas.addEventListener("wheel", function (e) {
    cam.dist = Math.min(60, Math.max(0.5, cam.dist * Math.exp(0.001 * e.deltaY)));
    e.preventDefault();
    dirty = true;
  }, { passive: false });
  window.addEventListener("resize", resize);
  resize();
  requestAnimationFrame(tick);
})();
"""
