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
  // The first frame is drawn now, not on the first animation frame: a page that is loaded,
  // printed or captured before the browser schedules one (a busy or headless one) shows it.
  draw();
  dirty = false;
  requestAnimationFrame(tick);
})();
