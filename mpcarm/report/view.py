"""``view.html``: a self-contained page that plays a run's motion in 3-D (meshcat, three.js).

:func:`write_view` writes one HTML file that needs nothing else: no server, no network. It holds
meshcat's viewer (its bundled ``main.min.js``: three.js and its loaders), the scene and an
animation of the run, and plays it in any browser with WebGL, also from ``file://``.

The scene
---------
* **The arm.** A URDF arm by its visual meshes (the URDF's ``<visual>`` elements, placed by
  Pinocchio's kinematics, ``package://`` names resolved by :func:`mpcarm.model.robots.package_dirs`;
  :class:`UrdfArmGeometry`); its primitive shapes (box, cylinder, sphere) drawn as such. The
  paper's arm, which has no meshes, by its link geometry: a cylinder along each link of its DH chain
  (Table I), a module at each joint and a two-finger gripper (:class:`PaperArmGeometry`).
* **The paths.** The controlled point's reference (``y_ref``) and actual (``y``) positions as two
  lines: the reference green, the actual orange.
* **The controlled frame**, a triad (x red, y green, z blue) that rides on the tool.
* **Obstacles and planes**, for problems that will have them: a ``decorate`` callable gets the
  :class:`ViewScene` and adds them (:meth:`ViewScene.add_box`, :meth:`ViewScene.add_plane`,
  :meth:`ViewScene.add_sphere`), under the scene path ``obstacles``.

Size
----
Each mesh file is embedded once, however many links use it (a Panda's two fingers share one), and
everything, meshes and scene commands, is gzip-compressed, then base64-encoded into the page; the
page inflates it with the browser's ``DecompressionStream``. The motion is sampled at :data:`FPS`
frames per second (the run's own states at the nearest steps, not interpolated), what the eye needs.

The page
--------
It plays the motion in a loop. A fragment ``#t=1.5`` shows the state at t = 1.5 s, paused (so a
screenshot is deterministic); ``#hide=grid,axes,background,paths,tool,obstacles`` hides those parts
(any of :data:`HIDEABLE`; ``hud`` is the text and meshcat's controls). ``Space`` plays or pauses;
meshcat's "Open Controls" panel has a time slider. When the scene is drawn (and seeked), the page
sets ``window.mpcarmView.ready = true`` and appends ``[ready]`` to its title; ``window.mpcarmView.ms``
has when (ms since the navigation began) its script started, the scene was inflated, its commands
ran, and it was ready.

``mpcarm run`` writes ``view.html`` beside ``result.npz`` (``--no-view`` skips it); ``mpcarm view
RESULT_DIR`` writes it later from a result folder (:func:`load_run`), rebuilding the problem from the
problem file named by ``summary.json``'s ``problem_file``.

meshcat is the ``view`` extra (``pip install 'mpcarm[view]'``): without it :func:`write_view` raises
:class:`ViewUnavailable` saying so.
"""

from __future__ import annotations

import base64
import gzip
import hashlib
import html
import importlib.util
import json
import math
import struct
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mpcarm.exceptions import MpcarmError, ParameterError
from mpcarm.report.page import write_text_atomic

if TYPE_CHECKING:
    from mpcarm.arm.parameters import ArmParameters
    from mpcarm.model.description import RobotDescription
    from mpcarm.problem import Problem
    from mpcarm.simulation.simulate import SimulationResult

VIEW_FILE = "view.html"
"""The file name ``mpcarm run`` writes."""

FPS = 30
"""Frames per second of the page's animation (the run is sampled at this rate)."""

GRID_SPAN = 4.0
"""The floor grid's width in scene radii (:meth:`ViewScene.look_at`)."""
FOV_DEG = 75.0
"""meshcat's camera: its vertical field of view (degrees)."""

VIEW_DIRECTION = (math.cos(math.radians(20.0)) * math.cos(math.radians(-50.0)),
                  math.cos(math.radians(20.0)) * math.sin(math.radians(-50.0)),
                  math.sin(math.radians(20.0)))
"""From where the camera looks at the motion: azimuth -50 degrees from +x, elevation 20 degrees."""

INSTALL_HINT = "pip install 'mpcarm[view]'"
"""How to install what the view needs."""

HIDEABLE = ("grid", "axes", "background", "paths", "tool", "obstacles", "robot", "hud")
"""Parts of the scene the page's ``#hide=`` fragment can hide."""

REFERENCE_COLOUR = 0x2CA02C
ACTUAL_COLOUR = 0xFF7F0E
_NS = "mpcarm"  # scene paths: /meshcat/<part>/...


class ViewUnavailable(MpcarmError):
    """The view cannot be written: meshcat is missing, or the arm's meshes cannot be read."""


def available() -> bool:
    """Whether meshcat, the view's package, is installed."""
    return importlib.util.find_spec("meshcat") is not None


def _require_meshcat() -> None:
    if not available():
        raise ViewUnavailable(f"view.html needs the package 'meshcat'; install the extra: {INSTALL_HINT}")


# -- the offline scene -----------------------------------------------------------------------------
class _Recorder:
    """A meshcat window that records the commands (no server): what ``static_html`` would hold.

    Mesh file contents (``_meshfile_object`` and ``_meshfile_geometry`` data) are taken out of the
    commands and kept once each (by their SHA-256); the command holds ``{"mpcarm_mesh": i}`` instead.
    """

    def __init__(self) -> None:
        self.commands: list[dict[str, Any]] = []
        self.meshes: list[tuple[str, bytes]] = []  # (format, contents)
        self._mesh_index: dict[str, int] = {}
        self._uuids = 0

    def _mesh_ref(self, fmt: str, data: Any) -> dict[str, int]:
        raw = data.data if hasattr(data, "data") and not isinstance(data, (str, bytes)) else data  # umsgpack.Ext
        raw = raw.encode("utf-8") if isinstance(raw, str) else bytes(raw)
        key = hashlib.sha256(raw).hexdigest()
        if key not in self._mesh_index:
            self._mesh_index[key] = len(self.meshes)
            self.meshes.append((fmt, raw))
        return {"mpcarm_mesh": self._mesh_index[key]}

    def _share_meshes(self, cmd: dict[str, Any]) -> None:
        obj = cmd.get("object")
        if not isinstance(obj, dict):
            return
        inner = obj.get("object", {})
        if inner.get("type") == "_meshfile_object" and "data" in inner:
            inner["data"] = self._mesh_ref(inner.get("format", ""), inner["data"])
        for geom in obj.get("geometries", ()):
            if geom.get("type") in ("_meshfile", "_meshfile_geometry") and "data" in geom:
                geom["data"] = self._mesh_ref(geom.get("format", ""), geom["data"])

    def _stable_uuids(self, cmd: dict[str, Any]) -> None:
        """Replace meshcat's random uuids (uuid1 per object) by numbered ones, so that a page is reproducible."""
        found: dict[str, str] = {}

        def collect(x: Any) -> None:
            if isinstance(x, dict):
                u = x.get("uuid")
                if isinstance(u, str) and u not in found:
                    self._uuids += 1
                    found[u] = str(uuid.UUID(int=self._uuids))
                for v in x.values():
                    collect(v)
            elif isinstance(x, list):
                for v in x:
                    collect(v)

        def replace(x: Any) -> Any:
            if isinstance(x, dict):
                return {k: replace(v) for k, v in x.items()}
            if isinstance(x, list):
                return [replace(v) for v in x]
            return found.get(x, x) if isinstance(x, str) else x

        collect(cmd.get("object"))
        if found:
            cmd["object"] = replace(cmd["object"])

    def send(self, command: Any) -> None:
        """Record one meshcat command (anything with ``lower()``)."""
        cmd = command.lower()
        if cmd.get("type") == "set_object":
            self._share_meshes(cmd)
            self._stable_uuids(cmd)
        self.commands.append(cmd)

    def get_scene(self) -> str:  # meshcat.Visualizer.static_html asks its window for this
        """Not used: :meth:`ViewScene.html` writes the page."""
        raise NotImplementedError("use ViewScene.html()")


@dataclass(frozen=True)
class Camera:
    """Where the page's camera is: it looks from ``eye`` at ``target``, z up, ``fov_deg`` vertical."""

    target: np.ndarray
    eye: np.ndarray
    fov_deg: float = FOV_DEG

    def project(self, points: np.ndarray, width: int, height: int) -> np.ndarray:
        """Pixel coordinates (column, row) of world points on a ``width`` x ``height`` page, shape (K, 2).

        three.js's perspective projection of meshcat's camera (its up vector the world's z).
        """
        p = np.atleast_2d(np.asarray(points, dtype=float))
        back = self.eye - self.target
        back = back / np.linalg.norm(back)
        right = np.cross([0.0, 0.0, 1.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        rel = p - self.eye
        xc, yc, zc = rel @ right, rel @ up, rel @ back
        f = 1.0 / math.tan(math.radians(self.fov_deg) / 2.0)
        ndc_x = f * xc / (-zc) / (width / height)
        ndc_y = f * yc / (-zc)
        return np.stack([(ndc_x + 1.0) / 2.0 * width, (1.0 - ndc_y) / 2.0 * height], axis=1)


class ViewScene:
    """A meshcat scene and its animation, recorded offline, that :meth:`html` makes into a page.

    Parameters
    ----------
    title : str
        The page's title (and the heading on it).
    fps : int
        Frames per second of the animation's clips.

    Attributes
    ----------
    visualizer : meshcat.Visualizer
        The scene (its commands are recorded, not sent anywhere); ``visualizer["obstacles/x"]``
        and so on take any meshcat geometry.
    animation : meshcat.animation.Animation
        The clips :meth:`animate` adds.
    camera : Camera or None
        Set by :meth:`look_at`.
    duration : float
        Length of the animation (s).
    """

    def __init__(self, title: str, fps: int = FPS) -> None:
        _require_meshcat()
        import meshcat
        from meshcat.animation import Animation

        self.title = title
        self.fps = int(fps)
        self._recorder = _Recorder()
        self.visualizer = meshcat.Visualizer(window=self._recorder)
        self.animation = Animation(default_framerate=self.fps)
        self.camera: Camera | None = None
        self.duration = 0.0
        self.info: dict[str, Any] = {}

    # -- drawing ---------------------------------------------------------------------------------
    def send(self, command: Any) -> None:
        """Record a meshcat command object (anything with ``lower()``) as it is."""
        self._recorder.send(command)

    def animate(self, path: str, times: np.ndarray, transforms: np.ndarray) -> None:
        """Move the scene node ``path`` through 4 x 4 ``transforms`` (K, 4, 4) at ``times`` (K,) (s)."""
        from meshcat.animation import AnimationClip, AnimationTrack
        from scipy.spatial.transform import Rotation

        frames = [float(x) for x in np.asarray(times, dtype=float) * self.fps]
        T = np.asarray(transforms, dtype=float)
        pos = np.round(T[:, :3, 3], 6).tolist()
        quat = np.round(Rotation.from_matrix(T[:, :3, :3]).as_quat(), 6).tolist()  # x, y, z, w: three.js's order
        clip = AnimationClip(tracks={
            "position": AnimationTrack("position", "vector3", frames, pos),
            "quaternion": AnimationTrack("quaternion", "quaternion", list(frames), quat),
        }, fps=self.fps)
        node = self.visualizer[path]
        self.animation.clips[node.path] = clip
        node.set_transform(T[0])
        self.duration = max(self.duration, float(times[-1]))

    def add_line(self, path: str, points: np.ndarray, colour: int) -> None:
        """A polyline through ``points`` (K, 3), in one colour (``0xRRGGBB``)."""
        import meshcat.geometry as mg

        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32).T)
        self.visualizer[path].set_object(mg.Line(mg.PointsGeometry(pts), mg.LineBasicMaterial(color=colour)))

    def _obstacle(self, name: str, geometry: Any, pose: np.ndarray, colour: int, opacity: float) -> None:
        import meshcat.geometry as mg

        material = mg.MeshLambertMaterial(color=colour, opacity=opacity, transparent=opacity < 1.0)
        node = self.visualizer[f"obstacles/{name}"]
        node.set_object(geometry, material)
        node.set_transform(pose)

    def add_box(self, name: str, size: Sequence[float], pose: np.ndarray | None = None, *,
                colour: int = 0xB03030, opacity: float = 0.6) -> None:
        """An obstacle box: edge lengths ``size`` (m) along its x, y, z, centred at the 4 x 4 ``pose``."""
        import meshcat.geometry as mg

        self._obstacle(name, mg.Box([float(s) for s in size]), np.eye(4) if pose is None else np.asarray(pose),
                       colour, opacity)

    def add_sphere(self, name: str, radius: float, centre: Sequence[float], *, colour: int = 0xB03030,
                   opacity: float = 0.6) -> None:
        """An obstacle sphere of ``radius`` (m) at ``centre``."""
        import meshcat.geometry as mg

        pose = np.eye(4)
        pose[:3, 3] = centre
        self._obstacle(name, mg.Sphere(float(radius)), pose, colour, opacity)

    def add_plane(self, name: str, point: Sequence[float], normal: Sequence[float], size: float = 1.0, *,
                  colour: int = 0x3060B0, opacity: float = 0.35) -> None:
        """A plane through ``point`` with ``normal``, drawn as a ``size`` x ``size`` m square (a thin box)."""
        import meshcat.geometry as mg

        n = np.asarray(normal, dtype=float)
        if not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0.0:
            raise ParameterError("normal", "must be a finite non-zero vector", normal)
        n = n / np.linalg.norm(n)
        helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        u = np.cross(n, helper)
        u /= np.linalg.norm(u)
        pose = np.eye(4)
        pose[:3, :3] = np.column_stack([u, np.cross(n, u), n])
        pose[:3, 3] = point
        self._obstacle(name, mg.Box([float(size), float(size), 0.002]), pose, colour, opacity)

    def look_at(self, points: np.ndarray, direction: Sequence[float] = VIEW_DIRECTION, margin: float = 1.1) -> Camera:
        """Place the camera so that ``points`` (K, 3) fit in view, looking along ``-direction``.

        The page sets it (meshcat's orbit controls then turn about the target).
        """
        p = np.asarray(points, dtype=float)
        lo, hi = p.min(axis=0), p.max(axis=0)
        target = (lo + hi) / 2.0
        radius = max(float(np.max(np.linalg.norm(p - target, axis=1))), 0.05)
        d = np.asarray(direction, dtype=float)
        d = d / np.linalg.norm(d)
        dist = margin * radius / math.sin(math.radians(FOV_DEG) / 2.0)
        self.camera = Camera(target=target, eye=target + dist * d)
        # meshcat's floor grid is 20 m wide in 0.5 m cells; seen from here its far lines merge into a
        # grey band at the horizon. Scaled to the scene it is a floor of GRID_SPAN radii.
        scale = min(1.0, GRID_SPAN * radius / 20.0)
        self.visualizer["/Grid"].set_property("scale", [scale, scale, scale])
        return self.camera

    # -- the page --------------------------------------------------------------------------------
    def payload(self) -> bytes:
        """The scene as the page carries it: gzip of length-prefixed chunks (a JSON header, the meshes, the commands).

        Chunk 0 is the header (JSON: title, info, duration, meshes' formats, number of commands),
        chunks 1..M the mesh files, then the meshcat commands (msgpack), the animation last.
        """
        import umsgpack
        from meshcat.commands import SetAnimation

        rec = self._recorder
        commands = list(rec.commands)
        if self.animation.clips:
            commands.append(SetAnimation(self.animation, play=True, repetitions=1_000_000).lower())
        cam = None if self.camera is None else {"eye": self.camera.eye.tolist(), "target": self.camera.target.tolist()}
        header = {"title": self.title, "duration": self.duration, "fps": self.fps, "info": self.info, "camera": cam,
                  "meshes": [fmt for fmt, _ in rec.meshes], "commands": len(commands)}
        chunks = [json.dumps(header).encode("utf-8"), *(raw for _, raw in rec.meshes),
                  *(umsgpack.packb(c) for c in commands)]
        blob = b"".join(struct.pack("<I", len(c)) + c for c in chunks)
        return gzip.compress(blob, compresslevel=1, mtime=0)  # level 6 is 12 % smaller, 7 x slower

    def html(self, viewer_src: str | None = None) -> str:
        """The page (a string of HTML): self-contained, or loading meshcat's viewer from ``viewer_src``.

        Parameters
        ----------
        viewer_src : str, optional
            A relative address of meshcat's viewer script (:func:`write_viewer_script`) that the page
            loads instead of holding it: for many views in one folder (the benchmark report's), which
            then share one copy. Default: the viewer inside the page.
        """
        data = base64.b64encode(self.payload()).decode("ascii")
        title = html.escape(self.title)
        if viewer_src is None:
            viewer = "<script>" + _meshcat_js().replace("</script", "<\\/script") + "</script>"
        else:
            viewer = f'<script src="{html.escape(viewer_src, quote=True)}"></script>'
        return (_PAGE.replace("@TITLE@", title).replace("<script>@MESHCAT_JS@</script>", viewer)
                .replace("@PLAYER_JS@", _PLAYER_JS).replace("@DATA@", data))


VIEWER_SCRIPT = "meshcat.min.js"
"""The file name :func:`write_viewer_script` writes."""


def write_viewer_script(folder: str | Path) -> Path:
    """Write meshcat's viewer script into ``folder`` (as :data:`VIEWER_SCRIPT`) for views made with ``viewer_src``.

    Returns
    -------
    pathlib.Path
        The file (rewritten only when its text differs).

    Raises
    ------
    ViewUnavailable
        meshcat is not installed.
    """
    _require_meshcat()
    out = Path(folder) / VIEWER_SCRIPT
    text = _meshcat_js()
    if not out.is_file() or out.read_text(encoding="utf-8") != text:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    return out


def _meshcat_js() -> str:
    """The viewer meshcat bundles (three.js and its loaders), ``meshcat/viewer/dist/main.min.js``."""
    import meshcat

    return (Path(meshcat.__file__).parent / "viewer" / "dist" / "main.min.js").read_text(encoding="utf-8")


_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>@TITLE@</title>
<style>
body { margin: 0; background: #ffffff; font-family: sans-serif; }
#meshcat-pane { width: 100vw; height: 100vh; overflow: hidden; }
#mpcarm-hud { position: absolute; left: 10px; top: 8px; color: #111; background: rgba(255,255,255,0.75);
  padding: 4px 8px; border-radius: 4px; font-size: 13px; line-height: 1.4; pointer-events: none; }
#mpcarm-hud .key { display: inline-block; width: 1.6em; height: 0.25em; vertical-align: middle; margin: 0 4px; }
</style>
</head>
<body>
<div id="meshcat-pane"></div>
<div id="mpcarm-hud"><b>@TITLE@</b><br><span id="mpcarm-time">loading ...</span><br>
<span class="key" style="background:#2ca02c"></span>reference
<span class="key" style="background:#ff7f0e"></span>actual (space: play / pause)</div>
<script>@MESHCAT_JS@</script>
<script type="application/octet-stream" id="mpcarm-scene">@DATA@</script>
<script>@PLAYER_JS@</script>
</body>
</html>
"""

_PLAYER_JS = r"""
(function () {
  "use strict";
  var state = window.mpcarmView = { ready: false, error: null };
  var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
  window.viewer = viewer;
  var PARTS = { grid: ["Grid"], axes: ["Axes"], paths: ["meshcat", "paths"], tool: ["meshcat", "tool"],
                obstacles: ["meshcat", "obstacles"], robot: ["meshcat", "robot"] };

  function options(text) {
    var out = { t: null, hide: [] };
    if (text === undefined)
      text = (window.location.hash || "").replace(/^#/, "") + "&" + (window.location.search || "").replace(/^\?/, "");
    text.split("&").forEach(function (kv) {
      var i = kv.indexOf("="); if (i < 0) return;
      var k = decodeURIComponent(kv.slice(0, i)), v = decodeURIComponent(kv.slice(i + 1));
      if (k === "t" && isFinite(parseFloat(v))) out.t = parseFloat(v);
      if (k === "hide") out.hide = v.split(",").filter(function (s) { return s.length > 0; });
    });
    return out;
  }

  function resolveMeshes(obj, meshes) {
    if (!obj || typeof obj !== "object") return;
    var items = [];
    if (obj.object) items.push(obj.object);
    (obj.geometries || []).forEach(function (g) { items.push(g); });
    items.forEach(function (it) {
      var d = it.data;
      if (d && typeof d === "object" && d.mpcarm_mesh !== undefined) it.data = meshes[d.mpcarm_mesh];
    });
  }

  // meshcat merges the geometries of a COLLADA file into one mesh with a group and a material each; a
  // geometry that has several materials itself brings an array of them, which three.js does not draw
  // (those parts of the UR5's links were missing). Such a geometry gets its first material.
  function singleMaterials(path) {
    var node = viewer.scene_tree.find(path.split("/").filter(function (s) { return s.length > 0; }));
    if (!node || !node.object) return;
    node.object.traverse(function (o) {
      if (o.isMesh && Array.isArray(o.material))
        o.material = o.material.map(function (m) { return Array.isArray(m) ? m[0] : m; });
    });
  }

  function decode64(text) {
    if (typeof Uint8Array.fromBase64 === "function") return Uint8Array.fromBase64(text);  // native, where there
    var bin = atob(text), n = bin.length, out = new Uint8Array(n);
    for (var i = 0; i < n; i++) out[i] = bin.charCodeAt(i);
    return out;
  }

  var timeLabel = document.getElementById("mpcarm-time");
  var duration = 0;
  function currentTime() {
    var a = viewer.animator.actions;
    return a.length ? a.reduce(function (m, x) { return Math.max(m, x.time); }, 0) : 0;
  }
  function tick() {
    timeLabel.textContent = "t = " + currentTime().toFixed(2) + " s of " + duration.toFixed(2) + " s" +
      (viewer.animator.playing ? "" : " (paused)");
    requestAnimationFrame(tick);
  }

  function apply(opts) {
    Object.keys(PARTS).forEach(function (p) {
      viewer.scene_tree.find(PARTS[p]).set_property("visible", opts.hide.indexOf(p) < 0);
    });
    viewer.set_property(["Background"], "visible", opts.hide.indexOf("background") < 0);
    var hud = opts.hide.indexOf("hud") < 0 ? "" : "none";
    document.getElementById("mpcarm-hud").style.display = hud;
    viewer.gui.domElement.style.display = hud;
    if (opts.t !== null) {
      viewer.animator.pause();
      viewer.animator.seek(opts.t);
    }
    viewer.set_dirty();
  }

  async function load() {
    state.ms = { script: performance.now() };  // since the navigation started
    var raw = decode64(document.getElementById("mpcarm-scene").textContent.trim());
    var stream = new Blob([raw]).stream().pipeThrough(new DecompressionStream("gzip"));
    var buf = new Uint8Array(await new Response(stream).arrayBuffer());
    var dv = new DataView(buf.buffer, buf.byteOffset, buf.byteLength), off = 0, chunks = [];
    while (off < buf.length) {
      var n = dv.getUint32(off, true);
      chunks.push(buf.subarray(off + 4, off + 4 + n));
      off += 4 + n;
    }
    state.ms.inflated = performance.now();
    var text = new TextDecoder();
    var header = JSON.parse(text.decode(chunks[0]));
    duration = header.duration;
    var meshes = header.meshes.map(function (fmt, i) {
      var c = chunks[1 + i];
      return (fmt === "stl") ? c : text.decode(c);
    });
    var base = viewer.handle_command.bind(viewer);
    viewer.handle_command = function (cmd) {
      if (cmd.type === "set_object") resolveMeshes(cmd.object, meshes);
      base(cmd);
      if (cmd.type === "set_object") singleMaterials(cmd.path);
    };
    for (var i = 1 + meshes.length; i < chunks.length; i++) viewer.handle_command_bytearray(chunks[i]);
    state.ms.scene = performance.now();
    if (header.camera) {  // meshcat's three.js world is its z-up world turned by Rx(-90 deg): (x, y, z) -> (x, z, -y)
      var e = header.camera.eye, c = header.camera.target;
      viewer.camera.position.set(e[0], e[2], -e[1]);
      viewer.controls.target.set(c[0], c[2], -c[1]);
      viewer.controls.update();
    }
    apply(options());
    window.addEventListener("hashchange", function () { apply(options()); });
    document.addEventListener("keydown", function (ev) {
      if (ev.code !== "Space") return;
      ev.preventDefault();
      if (viewer.animator.playing) viewer.animator.pause(); else viewer.animator.play();
    });
    tick();
    state.show = function (text) {  // what a fragment does, then a promise of two drawn frames
      apply(options(text));
      return new Promise(function (resolve) {
        requestAnimationFrame(function () { requestAnimationFrame(function () { resolve(true); }); });
      });
    };
    requestAnimationFrame(function () { requestAnimationFrame(function () {
      state.ms.ready = performance.now();
      state.ready = true; state.duration = duration;
      document.title = document.title + " [ready]";
    }); });
  }
  load().catch(function (err) {
    state.error = String(err); document.title = document.title + " [error]";
    document.getElementById("mpcarm-time").textContent = "error: " + err;
  });
})();
"""


# -- the arms --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Part:
    """A primitive of the paper's arm: its shape in DH frame ``frame`` (0 the base frame, -1 the world)."""

    frame: int
    shape: str  # "cylinder" (along the axis "x", "y" or "z") or "box"
    size: tuple[float, ...]  # cylinder: (length, radius); box: (sx, sy, sz)
    centre: tuple[float, float, float]
    axis: str = "z"
    colour: int = 0x9AA4B0


class PaperArmGeometry:
    """The paper's arm drawn from its link geometry: cylinders along its DH links, joint modules, a gripper.

    Link i of Table I is a cylinder between the origins of DH frames i - 1 and i, fixed in frame i
    (link 1 runs down its ``-y1``, links 2-4 back along ``-x_i``); each joint of the shoulder, the elbow and
    the wrist is a module, a cylinder along its axis; link 5 is the flange (``F`` to ``T`` along ``x5``) and
    a gripper of two fingers (``T`` to ``P``, across along ``z5``, the gripper's ``e_y``). The radii
    follow the inertia model of :meth:`ArmParameters.default` (solid cylinders of 60, 50 and 40 mm).

    Parameters
    ----------
    params : ArmParameters
    """

    LINK = 0x8FA3BF
    MODULE = 0x4A5868

    def __init__(self, params: ArmParameters) -> None:
        from mpcarm.arm import Arm

        self.arm = Arm(params)
        p = params
        self.parts: list[_Part] = [
            _Part(-1, "cylinder", (p.h0, 0.075), (0.0, 0.0, p.h0 / 2.0), "z", self.MODULE),
            _Part(1, "cylinder", (p.l1, 0.06), (0.0, -p.l1 / 2.0, 0.0), "y", self.LINK),
            _Part(1, "cylinder", (0.15, 0.065), (0.0, 0.0, 0.0), "z", self.MODULE),
            _Part(2, "cylinder", (p.l2, 0.055), (-p.l2 / 2.0, 0.0, 0.0), "x", self.LINK),
            _Part(2, "cylinder", (0.13, 0.06), (0.0, 0.0, 0.0), "z", self.MODULE),
            _Part(3, "cylinder", (p.l3, 0.05), (-p.l3 / 2.0, 0.0, 0.0), "x", self.LINK),
            _Part(3, "cylinder", (0.11, 0.05), (0.0, 0.0, 0.0), "z", self.MODULE),
            _Part(4, "cylinder", (p.l4, 0.045), (-p.l4 / 2.0, 0.0, 0.0), "x", self.LINK),
            _Part(5, "cylinder", (max(p.l5, 0.01), 0.04), (max(p.l5, 0.01) / 2.0, 0.0, 0.0), "x", self.MODULE),
            _Part(5, "box", (0.02, 0.05, 0.09), (p.l5, 0.0, 0.0), "z", self.MODULE),
            _Part(5, "box", (max(p.l6, 0.01), 0.03, 0.012), (p.l5 + max(p.l6, 0.01) / 2.0, 0.0, 0.03), "z",
                  self.LINK),
            _Part(5, "box", (max(p.l6, 0.01), 0.03, 0.012), (p.l5 + max(p.l6, 0.01) / 2.0, 0.0, -0.03), "z",
                  self.LINK),
        ]

    def draw(self, scene: ViewScene, root: str = "robot") -> None:
        """Add the parts to ``scene`` under ``root`` (``root/frame<i>/part<j>``)."""
        import meshcat.geometry as mg

        turn = {"x": _rot("z", -math.pi / 2.0), "y": np.eye(3), "z": _rot("x", math.pi / 2.0)}
        for j, part in enumerate(self.parts):
            if part.shape == "cylinder":
                geom = mg.Cylinder(part.size[0], part.size[1])
                R = turn[part.axis]
            else:
                geom = mg.Box(list(part.size))
                R = np.eye(3)
            pose = np.eye(4)
            pose[:3, :3] = R
            pose[:3, 3] = part.centre
            node = scene.visualizer[f"{root}/{self._frame_name(part.frame)}/part{j}"]
            node.set_object(geom, mg.MeshLambertMaterial(color=part.colour))
            node.set_transform(pose)

    @staticmethod
    def _frame_name(i: int) -> str:
        return "world" if i < 0 else f"frame{i}"

    def placements(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Transforms (K, 4, 4) of the moving scene nodes along joint angles ``q`` (K, 5), by node name."""
        frames = self.arm.frames(np.asarray(q, dtype=float))  # (K, 6, 4, 4)
        used = sorted({p.frame for p in self.parts if p.frame >= 0})
        return {self._frame_name(i): frames[:, i] for i in used}

    def points(self, q: np.ndarray) -> np.ndarray:
        """World points that bound the arm along ``q`` (the DH frames' origins and the gripper's tip)."""
        frames = self.arm.frames(np.asarray(q, dtype=float))
        p = self.arm.params
        tip = frames[:, -1, :3, 3] + frames[:, -1, :3, 0] * (p.l5 + p.l6)
        return np.concatenate([frames[:, :, :3, 3].reshape(-1, 3), tip, np.zeros((1, 3))])


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis].astype(float)


@dataclass(frozen=True)
class _Visual:
    """One ``<visual>`` of a URDF link: its shape, placement in the link, scale and colour."""

    link: str
    index: int
    origin: np.ndarray  # 4 x 4, in the link's frame
    kind: str  # "mesh", "box", "cylinder", "sphere"
    params: tuple[float, ...]  # box: size; cylinder: radius, length; sphere: radius; mesh: ()
    filename: str = ""
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rgba: tuple[float, float, float, float] | None = None


class UrdfArmGeometry:
    """A URDF arm drawn by its visual geometry (its ``<visual>`` meshes and primitives), placed by Pinocchio.

    The ``<visual>`` elements are read from the URDF itself (``package://`` names resolved by
    :func:`mpcarm.model.robots.package_dirs` and the URDF's folders, other names relative to the URDF);
    each link's pose comes from Pinocchio's kinematics of the URDF's full model, the run's joint angles
    (those of :attr:`RobotDescription.base_model`) mapped onto it by joint name and the locked joints at
    their values. Meshes (``.dae``, ``.stl``, ``.obj``) go into the page as they are (a ``.dae`` through
    Pinocchio's ``DaeMeshGeometry``, which embeds its textures), so the page shows the arm's own colours.

    Pinocchio's ``MeshcatVisualizer`` would load the same scene, but it builds the geometry model first,
    which reads every mesh through coal (assimp) into collision structures the page does not use: about
    a second for a Panda, the most of writing its view.

    Parameters
    ----------
    robot : RobotDescription

    Raises
    ------
    ViewUnavailable
        A mesh file the URDF names does not exist, or its format is not one of .dae, .stl, .obj.
    """

    def __init__(self, robot: RobotDescription) -> None:
        import pinocchio as pin

        from mpcarm.model import urdf_edit

        self.robot = robot
        xml, where = urdf_edit.read_urdf(robot.urdf)
        xml = urdf_edit.resolve_package_uris(xml, _package_dirs(robot.urdf))
        root = urdf_edit.parse_urdf(xml)
        full = pin.buildModelFromXML(xml)
        self.model, self.data = full, full.createData()
        self.visuals = self._read_visuals(root, Path(robot.urdf).resolve().parent, where)
        self._frames = {}
        for v in self.visuals:
            if v.link not in self._frames:
                self._frames[v.link] = full.getFrameId(v.link, pin.FrameType.BODY)
        self._q0 = pin.neutral(full)
        self._slots = []  # per joint of the run: (idx_q in the full model, nq there: 1, or 2 for cos, sin)
        for name in robot.base_model.joint_names:
            joint = full.joints[full.getJointId(name)]
            self._slots.append((joint.idx_q, joint.nq))
        for name, value in robot.locked_joints.items():
            joint = full.joints[full.getJointId(name)]
            self._set(self._q0, joint.idx_q, joint.nq, float(value))

    @staticmethod
    def _read_visuals(root: Any, folder: Path, where: str) -> list[_Visual]:
        from mpcarm.model.urdf_edit import rpy_matrix

        def floats(text: str | None, default: Sequence[float]) -> tuple[float, ...]:
            return tuple(float(x) for x in text.split()) if text else tuple(default)

        def colour(material: Any) -> tuple[float, float, float, float] | None:
            if material is None:
                return None
            c = material.find("color")
            if c is not None and c.get("rgba"):
                return floats(c.get("rgba"), ())[:4]
            return named.get(material.get("name", ""))

        named: dict[str, tuple[float, float, float, float] | None] = {}
        for m in root.findall("material"):
            named[m.get("name", "")] = colour(m) if m.find("color") is not None else None
        out = []
        for link in root.findall("link"):
            for j, vis in enumerate(link.findall("visual")):
                origin = np.eye(4)
                o = vis.find("origin")
                if o is not None:
                    origin[:3, :3] = rpy_matrix(floats(o.get("rpy"), (0, 0, 0)))
                    origin[:3, 3] = floats(o.get("xyz"), (0, 0, 0))
                geom = vis.find("geometry")
                shape = next(iter(geom), None) if geom is not None else None
                if shape is None:
                    continue
                rgba = colour(vis.find("material"))
                name = link.get("name", "")
                if shape.tag == "mesh":
                    filename = shape.get("filename", "")
                    if filename.startswith("file://"):
                        filename = filename[len("file://"):]
                    path = Path(filename)
                    if not path.is_absolute():
                        path = folder / path
                    if not path.is_file():
                        raise ViewUnavailable(f"{where}: link {name!r} names the mesh {shape.get('filename')!r}, "
                                              f"which is not a file (looked for {path})")
                    if path.suffix.lower() not in (".dae", ".stl", ".obj"):
                        raise ViewUnavailable(f"{where}: link {name!r}: the mesh {path.name} is not .dae, .stl or "
                                              ".obj, the formats the view reads")
                    scale = floats(shape.get("scale"), (1, 1, 1))
                    out.append(_Visual(name, j, origin, "mesh", (), str(path), tuple(scale[:3]), rgba))
                elif shape.tag == "box":
                    out.append(_Visual(name, j, origin, "box", floats(shape.get("size"), (0.1, 0.1, 0.1)), rgba=rgba))
                elif shape.tag == "cylinder":
                    out.append(_Visual(name, j, origin, "cylinder", (float(shape.get("radius", 0.05)),
                                                                     float(shape.get("length", 0.1))), rgba=rgba))
                elif shape.tag == "sphere":
                    out.append(_Visual(name, j, origin, "sphere", (float(shape.get("radius", 0.05)),), rgba=rgba))
        return out

    @staticmethod
    def _set(q: np.ndarray, i: int, nq: int, value: float) -> None:
        if nq == 1:
            q[i] = value
        else:
            q[i], q[i + 1] = math.cos(value), math.sin(value)

    def full_q(self, q: np.ndarray) -> np.ndarray:
        """The full model's configuration for the run's joint angles ``q`` (nj,)."""
        out = self._q0.copy()
        for (i, nq), v in zip(self._slots, q, strict=True):
            self._set(out, i, nq, float(v))
        return out

    def draw(self, scene: ViewScene, root: str = "robot") -> None:
        """Add the visuals to ``scene``: ``root/<link>/visual<j>``, each placed in its link."""
        import meshcat.geometry as mg

        for v in self.visuals:
            node = scene.visualizer[f"{root}/{v.link}/visual{v.index}"]
            rgba = v.rgba if v.rgba is not None else (0.7, 0.7, 0.72, 1.0)
            material = mg.MeshLambertMaterial(color=_hex(rgba), opacity=float(rgba[3]), transparent=rgba[3] < 1.0)
            pose = v.origin.copy()
            if v.kind == "mesh":
                suffix = Path(v.filename).suffix.lower()
                if suffix == ".dae":
                    from pinocchio.visualize.meshcat_visualizer import DaeMeshGeometry

                    obj = DaeMeshGeometry(v.filename)
                    obj.path = node.path
                    if v.rgba is not None:
                        obj.material = material
                    scene.send(obj)
                else:
                    loader = mg.StlMeshGeometry if suffix == ".stl" else mg.ObjMeshGeometry
                    node.set_object(loader.from_file(v.filename), material)
                pose[:3, :3] = pose[:3, :3] @ np.diag(v.scale)
            elif v.kind == "box":
                node.set_object(mg.Box(list(v.params[:3])), material)
            elif v.kind == "cylinder":  # URDF's along z, three.js's along y
                node.set_object(mg.Cylinder(v.params[1], v.params[0]), material)
                pose[:3, :3] = pose[:3, :3] @ _rot("x", math.pi / 2.0)
            else:
                node.set_object(mg.Sphere(v.params[0]), material)
            node.set_transform(pose)

    def placements(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Transforms (K, 4, 4) of the links that carry visuals along joint angles ``q`` (K, nj), by link name."""
        import pinocchio as pin

        out = {link: np.empty((len(q), 4, 4)) for link in self._frames}
        for k, qk in enumerate(np.asarray(q, dtype=float)):
            pin.framesForwardKinematics(self.model, self.data, self.full_q(qk))
            for link, fid in self._frames.items():
                out[link][k] = self.data.oMf[fid].homogeneous
        return out

    def points(self, q: np.ndarray) -> np.ndarray:
        """World points that bound the arm along ``q``: its joints' origins."""
        import pinocchio as pin

        pts = [np.zeros(3)]
        for qk in np.asarray(q, dtype=float):
            pin.forwardKinematics(self.model, self.data, self.full_q(qk))
            pts += [self.data.oMi[j].translation.copy() for j in range(1, self.model.njoints)]
        return np.array(pts)


def _hex(rgba: Sequence[float]) -> int:
    r, g, b = (min(255, max(0, round(float(x) * 255))) for x in rgba[:3])
    return (r << 16) | (g << 8) | b


def _package_dirs(urdf: Path) -> list[Path]:
    """Folders that resolve a URDF's ``package://`` names: example-robot-data's, the URDF's folder and 3 parents."""
    from mpcarm.model import robots

    dirs: list[Path] = []
    try:
        dirs += robots.package_dirs()
    except MpcarmError:
        pass
    here = Path(urdf).resolve().parent
    dirs += [here, *list(here.parents)[:3]]
    return dirs


# -- the run's view --------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunData:
    """What the view of a run needs: its problem and its motion.

    Attributes
    ----------
    problem : Problem
    t : numpy.ndarray, shape (K + 1,)
    q : numpy.ndarray, shape (K + 1, nj)
        The plant's joint angles.
    y, y_ref : numpy.ndarray, shape (K + 1, >= 3)
        The controlled point's actual and reference coordinates (the first three: its position).
    """

    problem: Problem
    t: np.ndarray
    q: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray

    @classmethod
    def of(cls, result: SimulationResult) -> RunData:
        """The view data of a :class:`~mpcarm.simulation.SimulationResult`."""
        return cls(result.problem, np.asarray(result.t), np.asarray(result.q), np.asarray(result.y),
                   np.asarray(result.y_ref))


def load_run(result_dir: str | Path, problem_file: str | Path | None = None) -> RunData:
    """The view data of a result folder: ``result.npz``, and the problem ``summary.json`` names.

    Parameters
    ----------
    result_dir : str or pathlib.Path
        A folder ``mpcarm run`` wrote (``result.npz`` and ``summary.json``).
    problem_file : str or pathlib.Path, optional
        The problem file to rebuild the arm from; default the one in ``summary.json``'s
        ``problem_file`` (the absolute path of the file the run was made from).

    Returns
    -------
    RunData

    Raises
    ------
    ViewUnavailable
        A file is missing, the summary names no problem file (and none is given) or it is gone, or
        the arrays do not fit the problem's arm.
    ProblemFileError
        The problem file does not load.
    """
    from mpcarm.problem import load_problem

    folder = Path(result_dir)
    npz, summ = folder / "result.npz", folder / "summary.json"
    for f in (npz, summ):
        if not f.is_file():
            raise ViewUnavailable(f"{folder} is not a result folder: no {f.name}")
    summary = json.loads(summ.read_text())
    if problem_file is None:
        problem_file = summary.get("problem_file")
        if not problem_file:
            raise ViewUnavailable(f"{summ} names no problem file (a run made before mpcarm stored it, or from a "
                                  "problem not read from a file); give it with --problem FILE")
        if not Path(problem_file).is_file():
            raise ViewUnavailable(f"the run's problem file {problem_file} (from {summ}) is gone; give it with "
                                  "--problem FILE")
    problem = load_problem(problem_file)
    with np.load(npz) as data:
        arrays = {k: np.asarray(data[k]) for k in ("t", "q", "y", "y_ref")}
    nj = problem.limit_model().q_min.shape[0] if problem.robot is None else len(problem.robot.base_model.joint_names)
    if arrays["q"].ndim != 2 or arrays["q"].shape[1] != nj:
        raise ViewUnavailable(f"{npz} has joint angles of shape {arrays['q'].shape}; the arm of {problem_file} has "
                              f"{nj} joints")
    return RunData(problem, **arrays)


def frame_indices(t: np.ndarray, fps: int = FPS) -> np.ndarray:
    """Indices of the samples of ``t`` nearest to every ``1 / fps`` s (the first and the last included)."""
    t = np.asarray(t, dtype=float)
    if len(t) < 2:
        return np.arange(len(t))
    grid = np.arange(t[0], t[-1], 1.0 / fps)
    idx = np.clip(np.searchsorted(t, grid), 0, len(t) - 1)
    prev = np.clip(idx - 1, 0, len(t) - 1)
    idx = np.where(np.abs(t[prev] - grid) <= np.abs(t[idx] - grid), prev, idx)
    return np.unique(np.concatenate([idx, [len(t) - 1]]))


def arm_geometry(problem: Problem) -> PaperArmGeometry | UrdfArmGeometry:
    """How the problem's arm is drawn: its URDF's visuals, or the paper's arm's link geometry."""
    if problem.robot is None:
        return PaperArmGeometry(problem.arm)
    return UrdfArmGeometry(problem.robot)


def tool_transforms(problem: Problem, q: np.ndarray) -> np.ndarray:
    """The controlled frame's pose (K, 4, 4) along ``q`` (K, nj): the paper's point, or the URDF's frame."""
    if problem.robot is None:
        from mpcarm.arm import Arm

        return Arm(problem.arm).fk(np.asarray(q, dtype=float), point=problem.path.point, s=problem.path.s)
    model = problem.robot.base_model
    out = np.tile(np.eye(4), (len(q), 1, 1))
    for k, qk in enumerate(np.asarray(q, dtype=float)):
        out[k, :3, 3], out[k, :3, :3] = model.frame_placement(np.ascontiguousarray(qk), problem.robot.frame)
    return out


def draw_task_constraints(scene: ViewScene, constraints: Sequence[Any], points: np.ndarray) -> None:
    """Add a problem's task-space constraints (:mod:`mpcarm.control.task_space`) to ``scene``.

    Keep-out spheres and boxes as translucent red solids of their geometry (the margin not drawn);
    planes as translucent blue squares through their closest point to the run's ``points`` (K, 3),
    wide enough to hold them (at least 0.5 m). Each is named ``obstacles/<name>``.
    """
    from mpcarm.control.task_space import Box, Plane, Sphere, constraint_names

    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    centre = pts.mean(axis=0) if len(pts) else np.zeros(3)
    span = max(0.5, 3.0 * float(np.max(np.linalg.norm(pts - centre, axis=1)))) if len(pts) else 1.0
    for c, name in zip(constraints, constraint_names(constraints), strict=True):
        if isinstance(c, Sphere):
            scene.add_sphere(name, c.radius, c.centre)
        elif isinstance(c, Box):
            pose = np.eye(4)
            pose[:3, :3] = np.eye(3) if c.rotation is None else c.rotation
            pose[:3, 3] = c.centre
            scene.add_box(name, 2.0 * np.asarray(c.half_extents), pose)
        elif isinstance(c, Plane):
            n = np.asarray(c.normal, dtype=float)
            on = centre - (float(n @ centre) - c.offset) * n  # the run's centre projected onto the plane
            scene.add_plane(name, on, n, size=span)


def build_view(run: RunData, *, fps: int = FPS, decorate: Callable[[ViewScene], None] | None = None) -> ViewScene:
    """The scene of a run: the arm moving, its paths, the controlled frame (the module docstring).

    Parameters
    ----------
    run : RunData
    fps : int
        Frames per second of the animation, >= 1.
    decorate : callable, optional
        Called with the scene before the camera is placed: adds obstacles and planes.

    Returns
    -------
    ViewScene
    """
    if isinstance(fps, bool) or not isinstance(fps, (int, np.integer)) or not 1 <= fps <= 240:
        raise ParameterError("fps", f"must be an integer in [1, 240], got {fps!r}", fps)
    p = run.problem
    robot = "paper arm" if p.robot is None else p.robot.name
    scene = ViewScene(f"mpcarm: {p.name} ({robot})", fps=int(fps))
    idx = frame_indices(run.t, fps)
    times, q = run.t[idx] - run.t[0], run.q[idx]
    geometry = arm_geometry(p)
    geometry.draw(scene)
    for name, T in geometry.placements(q).items():
        scene.animate(f"robot/{name}", times, T)
    scene.add_line("paths/reference", run.y_ref[:, :3], REFERENCE_COLOUR)
    scene.add_line("paths/actual", run.y[:, :3], ACTUAL_COLOUR)
    import meshcat.geometry as mg

    scene.visualizer["tool"].set_object(mg.triad(0.1))
    scene.animate("tool", times, tool_transforms(p, q))
    draw_task_constraints(scene, p.limits.task, np.concatenate([run.y[:, :3], run.y_ref[:, :3]]))
    if decorate is not None:
        decorate(scene)
    scene.look_at(np.concatenate([geometry.points(q), run.y[:, :3], run.y_ref[:, :3]]))
    scene.info = {"problem": p.name, "robot": robot, "point": p.point, "frames": int(len(idx)),
                  "problem_file": None if p.source is None else str(Path(p.source).resolve())}
    return scene


def write_view(run: RunData | SimulationResult, path: str | Path, *, fps: int = FPS,
               decorate: Callable[[ViewScene], None] | None = None, viewer_src: str | None = None) -> Path:
    """Write the run's ``view.html`` (the module docstring), atomically.

    Parameters
    ----------
    run : RunData or SimulationResult
    path : str or pathlib.Path
        The file to write.
    fps : int
        Frames per second of the animation.
    decorate : callable, optional
        Adds obstacles and planes to the scene (:func:`build_view`).
    viewer_src : str, optional
        Load meshcat's viewer from this address, relative to the page (:meth:`ViewScene.html`,
        :func:`write_viewer_script`), instead of holding it. Default: the page stands alone.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ViewUnavailable
        meshcat is not installed, or the arm's meshes cannot be read.
    """
    if not isinstance(run, RunData):
        run = RunData.of(run)
    text = build_view(run, fps=fps, decorate=decorate).html(viewer_src)
    return write_text_atomic(path, text)
