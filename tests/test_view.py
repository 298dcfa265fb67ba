"""view.html (mpcarm/report/view.py): what the page holds, and what a real browser shows of it.

The motion of these views is a problem's planned reference (``Problem.make_reference``: the joint
angles, the tool's path), which is all a view reads of a run; the closed loops that write a view
through ``mpcarm run`` are in ``tests/test_cli.py``.

The browser test opens the page in headless Chromium (``mpcarm.report.browser``, the DevTools
protocol over a pipe; WebGL on SwiftShader) at two times of the motion. Without Chromium it is
skipped, saying how to install it; ``.ci/run`` installs it, so CI always runs it.

``python tests/test_view.py VIEW.html docs/img/view.png --t 2`` writes the README's screenshot with
the same helper the test uses (:func:`shoot`).
"""

from __future__ import annotations

import base64
import gzip
import io
import json
import re
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("meshcat", reason="the view extra: pip install 'mpcarm[view]'")

from browser_support import NAMESPACES, chromium, urls  # noqa: E402

from mpcarm.problem import load_problem  # noqa: E402
from mpcarm.report import browser  # noqa: E402
from mpcarm.report.view import (  # noqa: E402
    FPS,
    PaperArmGeometry,
    RunData,
    UrdfArmGeometry,
    ViewScene,
    ViewUnavailable,
    build_view,
    frame_indices,
    load_run,
    tool_transforms,
    write_view,
)

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
HIDE_ALL_BUT_ARM = ("grid", "axes", "background", "paths", "tool", "obstacles", "hud")


def reference_run(name: str) -> RunData:
    """A view's data from the problem's planned reference (its joint angles and tool path)."""
    problem = load_problem(PROBLEMS / f"{name}.toml")
    ref = problem.make_reference()
    return RunData(problem, ref.t, ref.q, ref.y, ref.y)


@pytest.fixture(scope="module")
def panda() -> RunData:
    return reference_run("panda_line_arc")


@pytest.fixture(scope="module")
def paper() -> RunData:
    return reference_run("paper_demo")


@pytest.fixture(scope="module")
def panda_page(panda: RunData, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_view(panda, tmp_path_factory.mktemp("view") / "view.html")


def decode(page: str) -> tuple[dict, list[bytes], list[bytes]]:
    """(header, mesh files, msgpack commands) of a page's embedded scene."""
    data = re.search(r'<script type="application/octet-stream" id="mpcarm-scene">([^<]*)</script>', page).group(1)
    blob = gzip.decompress(base64.b64decode(data))
    chunks, off = [], 0
    while off < len(blob):
        (n,) = struct.unpack_from("<I", blob, off)
        chunks.append(blob[off + 4:off + 4 + n])
        off += 4 + n
    header = json.loads(chunks[0])
    m = len(header["meshes"])
    assert header["commands"] == len(chunks) - 1 - m
    return header, chunks[1:1 + m], chunks[1 + m:]


def commands(raw: list[bytes]) -> list[dict]:
    import umsgpack

    return [umsgpack.unpackb(c) for c in raw]


# -- what the page holds -------------------------------------------------------------------------
def test_page_is_self_contained_offline(panda_page: Path) -> None:
    """No external script, style or address: the only http(s) strings are XML namespaces, in the page and its meshes."""
    page = panda_page.read_text()
    header, meshes, raw = decode(page)
    found = urls(page) | {u for m in meshes for u in urls(m.decode("utf-8", "replace"))}
    assert found, "expected the namespaces at least (the meshes are COLLADA)"
    assert all(u.startswith(NAMESPACES) for u in found), sorted(u for u in found if not u.startswith(NAMESPACES))
    markup = re.sub(r"(?s)(<script[^>]*>).*?</script>", r"\1</script>", page)  # the page without its scripts
    assert not re.search(r"<(link|img|iframe)\b|\ssrc=|@import|url\(", markup), markup


def test_each_mesh_file_is_embedded_once(panda: RunData, panda_page: Path) -> None:
    """The Panda's two fingers share finger.dae: the page holds each distinct file once, and every link's mesh."""
    geometry = UrdfArmGeometry(panda.problem.robot)
    files = [v.filename for v in geometry.visuals if v.kind == "mesh"]
    assert len(files) > len(set(files))  # a shared mesh, so the test means something
    _, meshes, raw = decode(panda_page.read_text())
    assert sorted(meshes) == sorted(Path(f).read_bytes() for f in set(files))
    refs = [c["object"]["object"]["data"]["mpcarm_mesh"] for c in commands(raw)
            if c["type"] == "set_object" and c["object"]["object"].get("type") == "_meshfile_object"]
    assert len(refs) == len(files) and set(refs) == set(range(len(meshes)))


def test_motion_is_sampled_at_the_frame_rate(panda: RunData, panda_page: Path) -> None:
    header, _, raw = decode(panda_page.read_text())
    (anim,) = [c for c in commands(raw) if c["type"] == "set_animation"]
    duration = float(panda.t[-1] - panda.t[0])
    assert header["duration"] == pytest.approx(duration)
    robot = [a for a in anim["animations"] if a["path"].startswith("/meshcat/robot/")]
    links = {v.link for v in UrdfArmGeometry(panda.problem.robot).visuals}
    assert {a["path"].rsplit("/", 1)[1] for a in robot} == links
    for a in anim["animations"]:
        assert a["clip"]["fps"] == FPS
        for track in a["clip"]["tracks"]:
            times = np.array([k["time"] for k in track["keys"]]) / FPS
            assert times[0] == 0.0 and times[-1] == pytest.approx(duration)
            gaps = np.diff(times)  # the nearest samples, each within Ts / 2 of its frame's time
            assert np.all(gaps > 0) and np.max(gaps) <= 1.0 / FPS + panda.problem.Ts + 1e-9
            assert len(times) == pytest.approx(duration * FPS, abs=2)


def test_frame_indices_pick_the_nearest_samples() -> None:
    t = np.arange(0, 101) * 0.01  # 1 s at 100 Hz
    idx = frame_indices(t, 30)
    assert idx[0] == 0 and idx[-1] == 100 and len(idx) == 31
    assert np.all(np.abs(t[idx[:-1]] - np.arange(30) / 30) <= 0.005 + 1e-12)


def test_tool_triad_follows_the_controlled_frame(panda: RunData, paper: RunData) -> None:
    """The triad's pose is the controlled point's: its origin on the run's y, for the URDF arm and the paper's."""
    for run in (panda, paper):
        T = tool_transforms(run.problem, run.q)
        assert np.allclose(T[:, :3, 3], run.y[:, :3], atol=1e-9)
        assert np.allclose(np.einsum("kji,kjl->kil", T[:, :3, :3], T[:, :3, :3]), np.eye(3), atol=1e-9)


def test_paper_arm_links_join_its_dh_frames(paper: RunData) -> None:
    """Each link cylinder of the paper's arm runs between the origins of DH frames i-1 and i."""
    geometry = PaperArmGeometry(paper.problem.arm)
    q = paper.q[::100]
    frames = geometry.arm.frames(q)
    place = geometry.placements(q)
    p = paper.problem.arm
    for i, length in ((1, p.l1), (2, p.l2), (3, p.l3), (4, p.l4)):
        (part,) = [x for x in geometry.parts if x.frame == i and x.colour == geometry.LINK]
        assert part.size[0] == pytest.approx(length)
        centre = place[f"frame{i}"][:, :3, :3] @ np.array(part.centre) + place[f"frame{i}"][:, :3, 3]
        assert np.allclose(centre, (frames[:, i - 1, :3, 3] + frames[:, i, :3, 3]) / 2.0, atol=1e-12)


def test_paper_arm_page_draws_its_parts_and_paths(paper: RunData) -> None:
    header, meshes, raw = decode(build_view(paper).html())
    assert meshes == [] and header["info"]["robot"] == "paper arm"
    paths = {c["path"] for c in commands(raw) if c["type"] == "set_object"}
    n_parts = len(PaperArmGeometry(paper.problem.arm).parts)
    assert len([x for x in paths if x.startswith("/meshcat/robot/")]) == n_parts
    assert {"/meshcat/paths/reference", "/meshcat/paths/actual", "/meshcat/tool"} <= paths


def test_obstacles_hook_adds_boxes_spheres_and_planes(paper: RunData) -> None:
    def decorate(scene: ViewScene) -> None:
        scene.add_box("table", (0.6, 0.4, 0.02), colour=0x806040)
        scene.add_sphere("ball", 0.05, (0.4, 0.0, 0.3))
        scene.add_plane("wall", (0.7, 0.0, 0.3), (-1.0, 0.0, 0.0), size=0.8)

    _, _, raw = decode(build_view(paper, decorate=decorate).html())
    placed = {c["path"]: c for c in commands(raw) if c["path"].startswith("/meshcat/obstacles/")}
    assert {"/meshcat/obstacles/table", "/meshcat/obstacles/ball", "/meshcat/obstacles/wall"} <= set(placed)
    scene = ViewScene("x")
    with pytest.raises(ValueError, match="normal"):
        scene.add_plane("bad", (0, 0, 0), (0, 0, 0))


def test_camera_puts_the_target_in_the_middle(paper: RunData) -> None:
    camera = build_view(paper).camera
    assert np.allclose(camera.project(camera.target, 800, 600), [[400.0, 300.0]])
    above = camera.target + [0.0, 0.0, 0.1]
    assert camera.project(above, 800, 600)[0, 1] < 300.0  # z is up on the screen


def test_fps_is_checked(paper: RunData) -> None:
    with pytest.raises(ValueError, match="fps"):
        build_view(paper, fps=0)


def test_load_run_needs_a_result_folder_and_its_problem(tmp_path: Path, paper: RunData) -> None:
    with pytest.raises(ViewUnavailable, match="no result.npz"):
        load_run(tmp_path)
    np.savez(tmp_path / "result.npz", t=paper.t, q=paper.q, y=paper.y, y_ref=paper.y)
    (tmp_path / "summary.json").write_text(json.dumps({"problem": "paper_demo"}))
    with pytest.raises(ViewUnavailable, match="--problem"):
        load_run(tmp_path)
    (tmp_path / "summary.json").write_text(json.dumps({"problem_file": str(tmp_path / "gone.toml")}))
    with pytest.raises(ViewUnavailable, match="gone.toml"):
        load_run(tmp_path)
    run = load_run(tmp_path, PROBLEMS / "paper_demo.toml")
    assert np.array_equal(run.q, paper.q) and run.problem.name == "paper_demo"
    with pytest.raises(ViewUnavailable, match="has 7 joints"):
        load_run(tmp_path, PROBLEMS / "panda_line_arc.toml")


def test_page_size_of_a_10_s_panda_run_is_within_20_mb(panda: RunData) -> None:
    """The Panda's meshes are 10.5 MB of COLLADA; the page of a 10 s motion (its reference, stretched) stays small."""
    k = int(np.ceil(10.0 / float(panda.t[-1])))
    t = np.concatenate([panda.t + i * (panda.t[-1] + panda.problem.Ts) for i in range(k)])
    tile = lambda a: np.concatenate([a] * k)  # noqa: E731
    run = RunData(panda.problem, t, tile(panda.q), tile(panda.y), tile(panda.y_ref))
    assert t[-1] >= 10.0
    assert len(build_view(run).html().encode("utf-8")) <= 20e6


# -- in a real browser ---------------------------------------------------------------------------
def png_pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def shoot(b: browser.HeadlessChromium, view: Path, t: float, *, hide: tuple[str, ...] = (), fresh: bool = True,
          out: Path | None = None) -> np.ndarray:
    """A screenshot (H, W, 3 uint8) of ``view`` at time ``t``: the page opened at ``#t=<t>&hide=...`` (``fresh``),
    or the open page seeked there (``mpcarmView.show``, what a new fragment does); written to ``out`` too."""
    if fresh:
        b.open_view(view, f"t={t!r}" + (f"&hide={','.join(hide)}" if hide else ""))
    else:
        b.show(t, hide)
    png = b.screenshot()
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
    return png_pixels(png)


def projected_joints(run: RunData, t: float, width: int, height: int) -> np.ndarray:
    """Where the arm's joints are on the page at time t (K, 2 pixels), by the page's camera."""
    k = int(np.argmin(np.abs(run.t - t)))
    pts = UrdfArmGeometry(run.problem.robot).points(run.q[k:k + 1])
    return build_view(run).camera.project(pts, width, height)


def expected_box(run: RunData, t: float, width: int, height: int, pad: float = 0.12) -> tuple[int, int, int, int]:
    """The screen rectangle (x0, y0, x1, y1) the arm must lie in at time t: its joints +- ``pad`` m, projected."""
    k = int(np.argmin(np.abs(run.t - t)))
    pts = UrdfArmGeometry(run.problem.robot).points(run.q[k:k + 1])
    corners = (pts[:, None, :] + pad * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]))
    px = build_view(run).camera.project(corners.reshape(-1, 3), width, height)
    x0, y0 = np.floor(px.min(axis=0)).astype(int)
    x1, y1 = np.ceil(px.max(axis=0)).astype(int)
    return max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)


@pytest.mark.slow
def test_browser_shows_the_arm_where_it_is_and_moving(panda: RunData, panda_page: Path) -> None:
    w, h = 800, 600
    t1, t2 = 1.0, 3.0
    with browser.HeadlessChromium(chromium(), width=w, height=h) as b:
        shots = [shoot(b, panda_page, t1, hide=HIDE_ALL_BUT_ARM),
                 shoot(b, panda_page, t2, hide=HIDE_ALL_BUT_ARM, fresh=False)]
        again = shoot(b, panda_page, t1, hide=HIDE_ALL_BUT_ARM)  # a new load at t1
    masks = [np.any(s < 235, axis=2) for s in shots]  # the page is white where nothing is drawn
    for t, mask in zip((t1, t2), masks, strict=True):
        x0, y0, x1, y1 = expected_box(panda, t, w, h)
        inside = mask[y0:y1, x0:x1].sum()
        assert mask.sum() > 0.02 * w * h, f"t = {t}: too few arm pixels ({mask.sum()})"
        assert inside >= 0.97 * mask.sum(), f"t = {t}: arm pixels outside the projected arm's box {(x0, y0, x1, y1)}"
        centre = np.argwhere(mask).mean(axis=0)[::-1]  # (x, y) of the drawn arm
        joints = projected_joints(panda, t, w, h).mean(axis=0)
        assert np.linalg.norm(centre - joints) < 0.06 * w, f"t = {t}: arm drawn at {centre}, its joints at {joints}"
    # It moves: between the two times many of the arm's pixels change.
    region = masks[0] | masks[1]
    changed = np.any(np.abs(shots[0].astype(int) - shots[1].astype(int)) > 40, axis=2) & region
    assert changed.sum() > 0.15 * region.sum(), f"only {changed.sum()} of {region.sum()} arm pixels changed"
    # Deterministic: the same time shows the same picture.
    assert np.mean(np.any(again != shots[0], axis=2)) < 0.001


@pytest.mark.slow
def test_browser_shows_the_paper_arm_and_its_scene(paper: RunData, tmp_path: Path) -> None:
    page = write_view(paper, tmp_path / "view.html")
    with browser.HeadlessChromium(chromium(), width=640, height=480) as b:
        full = shoot(b, page, 2.0)
        bare = shoot(b, page, 2.0, hide=HIDE_ALL_BUT_ARM, fresh=False)
    arm = np.any(bare < 235, axis=2)
    assert arm.sum() > 0.02 * 640 * 480
    assert np.mean(np.any(full != bare, axis=2)) > 0.5  # the background, grid, paths and text are drawn too


def main(argv: list[str] | None = None) -> int:
    """``python tests/test_view.py VIEW.html OUT.png [--t T]``: the README's screenshot, by :func:`shoot`."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("view", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--t", type=float, default=2.0)
    parser.add_argument("--size", default="960x600")
    args = parser.parse_args(argv)
    w, h = (int(x) for x in args.size.split("x"))
    with browser.HeadlessChromium(width=w, height=h) as b:
        shoot(b, args.view, args.t, out=args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
