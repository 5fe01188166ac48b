"""An interactive 3D view of a reconstruction: one self-contained HTML file, no library.

`write_html(path, rec, images_dir, queries=...)` inlines the model's points (coloured from the
images), the registered cameras as frusta with their names and, optionally, localised query
cameras in a second colour, with a small canvas renderer (~150 lines of JavaScript, no network,
no dependency): drag to orbit, shift-drag or right-drag to pan, wheel to zoom, double-click to
reset. It opens offline in any browser. Plotly (what hloc draws with) would add a 3.5 MB script
to every file and a Python dependency for the same picture.

When the page has drawn, `<body>` carries `data-rendered` (the number of points on the canvas)
and `data-cameras`; a script error lands in `data-error` (what the browser test reads).
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

MAX_POINTS = 60000  # points inlined (a random subset beyond): ~1.5 MB of JSON at most
DB_COLOUR, QUERY_COLOUR = "#e8833a", "#2fa8ff"


def _frustum(K: np.ndarray, w: int, h: int, R: np.ndarray, t: np.ndarray, depth: float) -> list[list[float]]:
    """World coordinates of the camera centre and its image corners at `depth` (cam_from_world R, t)."""
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float)
    rays = (np.linalg.inv(K) @ corners.T).T * depth
    centre = -R.T @ t
    world = (R.T @ rays.T).T + centre
    return [centre.round(5).tolist()] + world.round(5).tolist()


def scene_data(rec, images_dir: Path | None = None, queries: dict | None = None, *, title: str = "", seed: int = 0) -> dict:
    """What the page draws: points [[x, y, z, r, g, b], ...], cameras [{name, kind, frustum}]
    (kind "database" or "query"). `queries`: name -> {"R", "t", "K", "width", "height"} (world to
    camera, as `localize` gives them). Point colours come from the images when `images_dir` holds
    them (COLMAP's mean colour over each track), else grey."""
    if images_dir is not None and Path(images_dir).is_dir() and rec.num_points3D():
        try:
            rec.extract_colors_for_all_images(str(images_dir))
        except Exception:  # an image that moved: grey points rather than no page
            pass
    pts = [(p.xyz, p.color) for p in rec.points3D.values()]
    xyz = np.array([p[0] for p in pts], float).reshape(-1, 3)
    rgb = np.array([p[1] for p in pts], float).reshape(-1, 3)
    if len(xyz) > MAX_POINTS:
        keep = np.sort(np.random.default_rng(seed).choice(len(xyz), MAX_POINTS, replace=False))
        xyz, rgb = xyz[keep], rgb[keep]
    if len(rgb) and not rgb.any():
        rgb[:] = 150
    cams = []
    for im in rec.images.values():
        if not im.has_pose:
            continue
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        cam = rec.cameras[im.camera_id]
        cams.append(
            dict(
                name=im.name,
                kind="database",
                R=np.asarray(pose.rotation.matrix(), float),
                t=np.asarray(pose.translation, float),
                K=np.asarray(cam.calibration_matrix(), float),
                w=int(cam.width),
                h=int(cam.height),
            )
        )
    for name, q in (queries or {}).items():
        cams.append(
            dict(name=name, kind="query", R=np.asarray(q["R"]), t=np.asarray(q["t"]), K=np.asarray(q["K"]), w=q["width"], h=q["height"])
        )
    centres = np.array([-c["R"].T @ c["t"] for c in cams]).reshape(-1, 3)
    every = np.concatenate([xyz, centres]) if len(xyz) else centres
    extent = float(np.median(np.linalg.norm(every - np.median(every, 0), axis=1))) if len(every) else 1.0
    depth = 0.12 * (extent or 1.0)
    return {
        "title": title,
        "points": np.concatenate([xyz.round(4), rgb.round()], 1).tolist(),
        "cameras": [
            {"name": c["name"], "kind": c["kind"], "frustum": _frustum(c["K"], c["w"], c["h"], c["R"], c["t"], depth)} for c in cams
        ],
        "colours": {"database": DB_COLOUR, "query": QUERY_COLOUR},
    }


def write_html(path, rec, images_dir: Path | None = None, queries: dict | None = None, *, title: str = "") -> Path:
    """Write the page (module docstring) to `path`; returns it."""
    data = scene_data(rec, images_dir, queries, title=title)
    page = (
        _PAGE.replace("__DB__", DB_COLOUR)
        .replace("__QUERY__", QUERY_COLOUR)
        .replace("__TITLE__", html.escape(title or "reconstruction"))
        .replace("__DATA__", json.dumps(data, separators=(",", ":")).replace("</", "<\\/"))  # last: names stay as they are
    )
    path = Path(path)
    path.write_text(page, encoding="utf-8")
    return path


_PAGE = r"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>__TITLE__</title>
<style>
html,body{margin:0;height:100%;background:#14161a;color:#ddd;font:13px sans-serif;overflow:hidden}
canvas{display:block;width:100%;height:100%}
#info{position:absolute;left:10px;top:8px;pointer-events:none;text-shadow:0 0 3px black}
.db{color:__DB__}.q{color:__QUERY__}
</style></head>
<body>
<canvas id="c"></canvas>
<div id="info"><div id="title"></div><div id="counts"></div></div>
<script>
window.onerror = function (msg, src, line) { document.body.dataset.error = msg + " (line " + line + ")"; };
</script>
<script>
const D = __DATA__;
(function () {
  const cv = document.getElementById("c"), g = cv.getContext("2d");
  const P = D.points, C = D.cameras;
  let cx = 0, cy = 0, cz = 0, n = 0;
  for (const p of P) { cx += p[0]; cy += p[1]; cz += p[2]; n++; }
  for (const c of C) { cx += c.frustum[0][0]; cy += c.frustum[0][1]; cz += c.frustum[0][2]; n++; }
  n = Math.max(n, 1); const centre = [cx / n, cy / n, cz / n];
  let radius = 0;
  const dist = x => Math.hypot(x[0] - centre[0], x[1] - centre[1], x[2] - centre[2]);
  for (const c of C) radius = Math.max(radius, dist(c.frustum[0]));
  const ds = P.map(dist).sort((a, b) => a - b);
  if (ds.length) radius = Math.max(radius, ds[Math.floor(0.9 * (ds.length - 1))]);
  radius = radius || 1;
  // COLMAP's world: y down, z forward. Start behind the cameras, looking along their mean view
  // direction and a little down on the scene.
  let mx = 0, my = 0, mz = 0;
  for (const c of C) {
    const o = c.frustum[0];
    for (let i = 1; i <= 4; i++) { mx += c.frustum[i][0] - o[0]; my += c.frustum[i][1] - o[1]; mz += c.frustum[i][2] - o[2]; }
  }
  const mn = Math.hypot(mx, my, mz) || 1;
  const start = { yaw: C.length ? Math.atan2(mx, mz) : 0, pitch: Math.max(-1.2, Math.min(1.2, Math.asin(my / mn) + 0.35)),
                  dist: 1.7 * radius, tx: centre[0], ty: centre[1], tz: centre[2] };
  let v = Object.assign({}, start);
  function basis() {
    const cyw = Math.cos(v.yaw), syw = Math.sin(v.yaw), cp = Math.cos(v.pitch), sp = Math.sin(v.pitch);
    const f = [syw * cp, sp, cyw * cp];             // forward
    const r = [cyw, 0, -syw];                        // right
    const u = [f[1] * r[2] - f[2] * r[1], f[2] * r[0] - f[0] * r[2], f[0] * r[1] - f[1] * r[0]];  // down
    return { f, r, u, eye: [v.tx - f[0] * v.dist, v.ty - f[1] * v.dist, v.tz - f[2] * v.dist] };
  }
  function draw() {
    const w = cv.width = cv.clientWidth * devicePixelRatio, h = cv.height = cv.clientHeight * devicePixelRatio;
    g.fillStyle = "#14161a"; g.fillRect(0, 0, w, h);
    const b = basis(), foc = 0.9 * Math.min(w, h), s = 2.5 * devicePixelRatio;
    function proj(x, y, z) {
      const dx = x - b.eye[0], dy = y - b.eye[1], dz = z - b.eye[2];
      const zc = dx * b.f[0] + dy * b.f[1] + dz * b.f[2];
      if (zc <= 1e-6 * radius) return null;
      return [w / 2 + foc * (dx * b.r[0] + dy * b.r[1] + dz * b.r[2]) / zc, h / 2 + foc * (dx * b.u[0] + dy * b.u[1] + dz * b.u[2]) / zc];
    }
    let drawn = 0;
    for (const p of P) {
      const q = proj(p[0], p[1], p[2]);
      if (!q || q[0] < 0 || q[1] < 0 || q[0] >= w || q[1] >= h) continue;
      g.fillStyle = "rgb(" + p[3] + "," + p[4] + "," + p[5] + ")";
      g.fillRect(q[0] - s / 2, q[1] - s / 2, s, s); drawn++;
    }
    g.lineWidth = 1.5 * devicePixelRatio; g.font = (11 * devicePixelRatio) + "px sans-serif";
    for (const c of C) {
      const pts = c.frustum.map(x => proj(x[0], x[1], x[2]));
      if (pts.some(x => !x)) continue;
      g.strokeStyle = g.fillStyle = D.colours[c.kind];
      g.beginPath();
      for (let i = 1; i <= 4; i++) { g.moveTo(pts[0][0], pts[0][1]); g.lineTo(pts[i][0], pts[i][1]); }
      g.moveTo(pts[1][0], pts[1][1]); for (let i = 2; i <= 4; i++) g.lineTo(pts[i][0], pts[i][1]); g.closePath();
      g.stroke();
      g.fillText(c.name, pts[0][0] + 4, pts[0][1] - 4);
    }
    const nq = C.filter(c => c.kind === "query").length;
    document.getElementById("title").textContent = D.title;
    document.getElementById("counts").innerHTML = P.length + " points, <span class=db>" +
      (C.length - nq) + " cameras</span>" + (nq ? ", <span class=q>" + nq + " localised</span>" : "") +
      "<br><small>drag: orbit, shift/right-drag: pan, wheel: zoom, double-click: reset</small>";
    document.body.dataset.rendered = drawn; document.body.dataset.cameras = C.length;
  }
  let drag = null;
  cv.addEventListener("contextmenu", e => e.preventDefault());
  cv.addEventListener("mousedown", e => { drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 }; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", e => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y; drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      const b = basis(), k = v.dist / (0.9 * Math.min(cv.clientWidth, cv.clientHeight));
      v.tx -= (dx * b.r[0] + dy * b.u[0]) * k; v.ty -= (dx * b.r[1] + dy * b.u[1]) * k; v.tz -= (dx * b.r[2] + dy * b.u[2]) * k;
    } else { v.yaw += 0.008 * dx; v.pitch = Math.max(-1.5, Math.min(1.5, v.pitch - 0.008 * dy)); }
    draw();
  });
  cv.addEventListener("wheel", e => { e.preventDefault(); v.dist *= Math.exp(0.0015 * e.deltaY); draw(); }, { passive: false });
  cv.addEventListener("dblclick", () => { v = Object.assign({}, start); draw(); });
  window.addEventListener("resize", draw);
  draw();
})();
</script>
</body></html>
"""
