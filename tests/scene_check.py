"""Checks of a replay file's 3D scene against the simulator's own (tests/scene_probe.py), from
the recorded data alone: the SceneUpdate's primitives placed by the recorded body transforms
of a step are the geoms MuJoCo draws at that step (position, rotation, size, colour), and a
top-down drawing of both is the same picture. Shared by test_replay_scene.py and
test_libero.py."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

PROBE = str(Path(__file__).with_name("scene_probe.py"))
POS_TOL = 2e-5  # metres: the recorded coordinates have 5 decimals
ROT_TOL = 2e-5


def trial_messages(replay: Path, key: str) -> dict:
    """The scene update, the transforms by step and the actions of trial `key` in a replay."""
    topics: dict[str, list] = {}
    with open(replay, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            topics.setdefault(channel.topic, []).append(
                (message.log_time, json.loads(message.data))
            )
    starts = [t for t, m in topics["/replay/log"] if m["message"].startswith(f"{key}: ")]
    start = min(starts)  # the instruction line, at the trial's reset
    scene = [m for t, m in topics["/replay/scene"] if t == start]
    later = [t for t, _ in topics["/replay/scene"] if t > start]
    end = min(later) if later else float("inf")
    actions = [(t, m) for t, m in topics["/replay/action"] if start <= t < end]
    times = {0: start} | {m["step"]: t for t, m in actions}
    tf = {t: m["transforms"] for t, m in topics["/replay/tf"] if start <= t < end}
    return {
        "scene": scene,
        "tf": {step: tf[t] for step, t in times.items()},
        "actions": [m["values"] for _, m in actions],
    }


def quat_matrix(q: dict) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def vec(v: dict) -> np.ndarray:
    return np.array([v["x"], v["y"], v["z"]])


def primitives(scene: dict, transforms: list) -> list[dict]:
    """Every primitive of the scene in the world at a step: (kind, position, rotation, size,
    rgba, and for triangle lists the world points)."""
    frames = {"world": (np.zeros(3), np.eye(3))}
    for f in transforms:
        assert f["parent_frame_id"] == "world"
        frames[f["child_frame_id"]] = (vec(f["translation"]), quat_matrix(f["rotation"]))
    out = []
    for entity in scene["entities"]:
        base_pos, base_rot = frames[entity["frame_id"]]
        for kind in ("cubes", "spheres", "cylinders", "triangles"):
            for p in entity[kind]:
                rot = base_rot @ quat_matrix(p["pose"]["orientation"])
                pos = base_pos + base_rot @ vec(p["pose"]["position"])
                item = {
                    "kind": kind,
                    "pos": pos,
                    "rot": rot,
                    "rgba": [p["color"][c] for c in "rgba"],
                }
                if kind == "triangles":
                    item["points"] = np.array([vec(q) for q in p["points"]]) @ rot.T + pos
                    item["faces"] = len(p["indices"]) // 3
                    item["faces_index"] = p["indices"]
                else:
                    item["size"] = vec(p["size"])
                out.append(item)
    return out


def expected(geom: dict) -> list[tuple[str, np.ndarray, np.ndarray | None]]:
    """What a geom MuJoCo draws must be in the scene: (kind, centre, size) of its primitives."""
    pos, rot, size = (
        np.array(geom["pos"]),
        np.array(geom["mat"]).reshape(3, 3),
        np.array(geom["size"]),
    )
    z = rot[:, 2]
    kind = geom["type"]
    if kind == "mjGEOM_BOX":
        return [("cubes", pos, 2 * size)]
    if kind == "mjGEOM_SPHERE":
        return [("spheres", pos, np.full(3, 2 * size[0]))]
    if kind == "mjGEOM_ELLIPSOID":
        return [("spheres", pos, 2 * size)]
    # MuJoCo's drawn size of a cylinder or capsule is (radius, radius, half length)
    if kind == "mjGEOM_CYLINDER":
        return [("cylinders", pos, np.array([2 * size[0], 2 * size[1], 2 * size[2]]))]
    if kind == "mjGEOM_CAPSULE":
        d = 2 * size[0]
        return [
            ("cylinders", pos, np.array([d, d, 2 * size[2]])),
            ("spheres", pos + size[2] * z, np.full(3, d)),
            ("spheres", pos - size[2] * z, np.full(3, d)),
        ]
    if kind == "mjGEOM_PLANE":  # a 1 mm slab under the surface; MuJoCo draws its own extent
        return [("cubes", pos - 0.0005 * z, None)]
    if kind == "mjGEOM_MESH":
        return [("triangles", pos, None)]
    raise AssertionError(f"a geom of type {kind} in the test scene")


def check_step(scene: dict, transforms: list, drawn: list[dict]) -> None:
    """Every geom MuJoCo draws is in the recorded scene, placed, sized and coloured as MuJoCo
    has it, and the scene has nothing else."""
    prims = primitives(scene, transforms)
    unused = list(range(len(prims)))
    for geom in drawn:
        rot = np.array(geom["mat"]).reshape(3, 3)
        for kind, centre, size in expected(geom):
            match = [
                i
                for i in unused
                if prims[i]["kind"] == kind
                and np.abs(prims[i]["pos"] - centre).max() < POS_TOL
                and np.allclose(prims[i]["rgba"], geom["rgba"], atol=1e-6)
            ]
            assert match, f"geom {geom['geom']} ({kind}) at {centre} is not in the scene"
            p = prims[match[0]]
            unused.remove(match[0])
            assert np.abs(p["rot"] - rot).max() < ROT_TOL, geom
            if size is not None:
                assert np.allclose(p["size"], size, atol=2e-5), (geom, p["size"])
            if kind == "triangles":  # the simplified mesh lies in the mesh's box, and fills it
                low, high = np.array(geom["low"]), np.array(geom["high"])
                assert np.all(p["points"].min(0) >= low - POS_TOL), geom
                assert np.all(p["points"].max(0) <= high + POS_TOL), geom
                extent = p["points"].max(0) - p["points"].min(0)
                assert np.all(extent >= 0.8 * (high - low) - 0.01), (geom, extent, high - low)
                assert p["faces"] >= 4
    assert not unused, [prims[i]["kind"] for i in unused]


def top_down(
    items: list[tuple[np.ndarray, float]], box: tuple[float, float, float, float]
) -> np.ndarray:
    """A 200 x 200 top-down drawing: a disc per geom at its x, y, of its half extent."""
    from PIL import Image, ImageDraw

    x0, y0, x1, y1 = box
    image = Image.new("L", (200, 200), 0)
    pen = ImageDraw.Draw(image)
    for i, (pos, radius) in enumerate(items):
        u, v = (pos[0] - x0) / (x1 - x0) * 200, (pos[1] - y0) / (y1 - y0) * 200
        r = max(radius / (x1 - x0) * 200, 1.5)
        pen.ellipse((u - r, v - r, u + r, v + r), fill=40 + (i * 37) % 200)
    return np.asarray(image)


def check_drawing(scene: dict, transforms: list, drawn: list[dict]) -> float:
    """The fraction of pixels where a top-down drawing of the recorded geoms equals one of the
    geoms MuJoCo draws (each a disc at its centre of its half extent, a mesh of 1 cm; planes
    left out: they cover everything)."""
    prims = [
        p for p in primitives(scene, transforms) if p["kind"] != "cubes" or p["size"][2] > 0.0011
    ]
    mine, theirs = [], []
    for p in prims:
        if p["kind"] == "triangles":  # a mesh as a 1 cm disc at its origin
            mine.append((p["pos"], 0.01))
        else:
            mine.append((p["pos"], float(p["size"][:2].max()) / 2))
    for geom in drawn:
        for kind, centre, size in expected(geom):
            if geom["type"] == "mjGEOM_PLANE":
                continue
            if kind == "triangles":
                theirs.append((centre, 0.01))
            else:
                theirs.append((centre, float(size[:2].max()) / 2))

    def order(items: list) -> list:  # by height, then x: the same order for both
        return sorted(items, key=lambda it: (round(float(it[0][2]), 3), round(float(it[0][0]), 3)))

    mine, theirs = order(mine), order(theirs)
    assert len(mine) == len(theirs)
    pts = np.array([p for p, _ in theirs])
    box = (
        pts[:, 0].min() - 0.3,
        pts[:, 1].min() - 0.3,
        pts[:, 0].max() + 0.3,
        pts[:, 1].max() + 0.3,
    )
    a, b = top_down(mine, box), top_down(theirs, box)
    return float((a == b).mean())


def simulator_view(
    python: str,
    adapter: str,
    scenario: Path,
    overrides: dict,
    key: str,
    actions: list,
    steps: list[int],
    env: dict | None = None,
) -> dict[int, list]:
    """What MuJoCo draws at `steps` of trial `key`, replayed from the recorded actions in a
    fresh env by `python` (the main interpreter or a runtime's)."""
    work = scenario.parent / "probe-actions.json"
    work.write_text(json.dumps(actions[: max(steps)]))
    proc = subprocess.run(
        [python, PROBE, adapter, str(scenario), json.dumps(overrides), key, str(work),
         ",".join(map(str, steps))],
        capture_output=True, text=True, timeout=900, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    views = json.loads(proc.stdout.strip().splitlines()[-1])["steps"]
    return {int(k): v for k, v in views.items()}


def check_replay_scene(
    replay: Path,
    key: str,
    scenario: Path,
    overrides: dict,
    adapter: str,
    python: str = sys.executable,
    env: dict | None = None,
) -> dict:
    """The whole check for one replayed trial at three steps (first, middle, last)."""
    trial = trial_messages(replay, key)
    assert len(trial["scene"]) == 1, "one SceneUpdate at the trial's start"
    (scene,) = trial["scene"]
    assert scene["deletions"] == [scene["deletions"][0]] and scene["deletions"][0]["type"] == 1
    n = len(trial["actions"])
    steps = sorted({0, n // 2, n})
    views = simulator_view(python, adapter, scenario, overrides, key, trial["actions"], steps, env)
    agreement = {}
    for step in steps:
        check_step(scene, trial["tf"][step], views[step])
        agreement[step] = check_drawing(scene, trial["tf"][step], views[step])
        assert agreement[step] >= 0.999, agreement
    return {"steps": steps, "agreement": agreement, "entities": len(scene["entities"])}


def _tessellate(p: dict) -> np.ndarray:
    """A primitive as world triangles (n, 3, 3): a box's 12, a sphere's and a cylinder's
    polygons, a triangle list's own."""
    if p["kind"] == "triangles":
        return None  # drawn from its points and faces by the caller
    half = p["size"] / 2
    if p["kind"] == "cubes":  # each face in pieces of ~5 cm (a painter's algorithm sorts them)
        tris = []
        for axis in range(3):
            u_axis, v_axis = [a for a in range(3) if a != axis]
            nu = int(min(np.ceil(2 * half[u_axis] / 0.05), 12))
            nv = int(min(np.ceil(2 * half[v_axis] / 0.05), 12))
            us, vs = np.linspace(-1, 1, nu + 1), np.linspace(-1, 1, nv + 1)
            for sign in (-1.0, 1.0):
                for i in range(nu):
                    for j in range(nv):
                        quad = []
                        for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                            corner = np.zeros(3)
                            corner[axis] = sign
                            corner[u_axis], corner[v_axis] = us[i + du], vs[j + dv]
                            quad.append(corner * half)
                        tris += [np.array(quad[:3]), np.array([quad[0], quad[2], quad[3]])]
    elif p["kind"] == "spheres":
        u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 13), np.linspace(0, np.pi, 7))
        pts = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], -1) * half
        tris = []
        for i in range(6):
            for j in range(12):
                a, b, c2, d = pts[i, j], pts[i, j + 1], pts[i + 1, j + 1], pts[i + 1, j]
                tris += [np.array([a, b, c2]), np.array([a, c2, d])]
    else:  # cylinders
        t = np.linspace(0, 2 * np.pi, 17)
        ring = np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], -1) * half
        lift = np.array([0.0, 0.0, half[2]])
        top, bottom = ring + lift, ring - lift
        tris = []
        for j in range(16):
            tris += [np.array([bottom[j], bottom[j + 1], top[j + 1]])]
            tris += [np.array([bottom[j], top[j + 1], top[j]])]
            tris += [np.array([[0, 0, half[2]], top[j], top[j + 1]])]
            tris += [np.array([[0, 0, -half[2]], bottom[j + 1], bottom[j]])]
    return np.array(tris) @ p["rot"].T + p["pos"]


def draw_scene(scene: dict, transforms: list, out: Path, target: Sequence[float]) -> None:
    """A shaded perspective drawing of the recorded scene at a step (matplotlib, from the
    replay file's data alone), for the README."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    polys, colors = [], []
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for p in primitives(scene, transforms):
        if p["kind"] == "cubes" and (p["size"][2] <= 0.0011 or p["size"].max() > 3):
            continue  # planes and the floor: too large for a painter's algorithm
        if p["kind"] == "triangles":
            faces = np.array(p["faces_index"]).reshape(-1, 3)
            tris = p["points"][faces]
        else:
            tris = _tessellate(p)
        normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        shade = 0.45 + 0.55 * np.abs(normal @ light)
        rgb = np.array(p["rgba"][:3])
        for tri, s in zip(tris, shade, strict=True):
            polys.append(tri)
            colors.append((*np.clip(rgb * s, 0, 1), p["rgba"][3]))
    fig = plt.figure(figsize=(8, 6), dpi=100)
    ax = fig.add_subplot(projection="3d")
    ax.add_collection3d(Poly3DCollection(polys, facecolors=colors, edgecolors="none"))
    x, y, z = target
    ax.set(xlim=(x - 0.45, x + 0.45), ylim=(y - 0.45, y + 0.45), zlim=(z - 0.2, z + 0.5))
    ax.set_box_aspect((0.9, 0.9, 0.7))
    ax.view_init(elev=28, azim=-60)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
