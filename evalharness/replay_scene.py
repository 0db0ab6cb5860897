"""The whole scene of a replayed trial for Foxglove's 3D panel, built from the MuJoCo model.

Once per trial (on ``/replay/scene``, at the trial's first step) a ``foxglove.SceneUpdate``
deletes the previous trial's entities and adds the geoms and sites MuJoCo's own renderer draws
with its default options (groups 0-2, alpha > 0; Meta-World's goal is a site) as Foxglove
primitives, with MuJoCo's colour (the material's when the geom keeps the default colour;
textures are not carried):

* box -> cube, sphere and ellipsoid -> sphere (diameters), cylinder -> cylinder (its axis is z
  in both), capsule -> a cylinder and two spheres, plane -> a 1 mm slab under its surface (an
  infinite plane, size 0, as 10 m x 10 m);
* mesh -> a triangle list (vertices and indexed faces); a mesh of more than MESH_TRIANGLES faces
  simplified by vertex clustering on a grid of MESH_GRID or more (Meta-World's Sawyer: 67k
  triangles become 6k; a vertex moves by at most a cell's diagonal).

An entity per body that can move (a joint or a mocap body on its path to the world), locked to
its frame ``body/<name>``; one per visible site, locked to ``site/<name>`` (an env may write a
site's place into the data at any step: Meta-World moves its goal marker after the first); one
per body that cannot move, placed in ``world`` where the data has it after the reset (an env may
move such a body at its reset: Meta-World's drawer). Every step, `SceneBuilder.transforms` gives
those frames' world poses (``foxglove.FrameTransforms`` entries on ``/replay/tf``), so that the
scene moves with the simulation.

It reads only the model and the data's poses (``xpos``/``xquat``, ``site_xpos``/``site_xmat``,
which MuJoCo's renderer draws from too): the trial is the same with or without it.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

MESH_GRID = 0.002  # metres: the first cell of the mesh simplification
MESH_TRIANGLES = 1000  # at most, per mesh
VISIBLE_GROUPS = 3  # mjvOption's default: geom groups 0, 1 and 2 are drawn
INFINITE_PLANE = 5.0  # metres: the half size drawn for a plane of size 0
DIGITS = 5  # decimals of a coordinate in metres (10 micrometres)
_DEFAULT_RGBA = (0.5, 0.5, 0.5, 1.0)  # MuJoCo's default geom colour: the material's then
_ONE = np.array([1.0, 0.0, 0.0, 0.0])  # the identity quaternion (w x y z)


def _empty() -> dict[str, list[Any]]:
    return {"cubes": [], "spheres": [], "cylinders": [], "triangles": []}


def frame_name(model: Any, body: int) -> str:
    import mujoco

    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body)
    return f"body/{name if name else body}"


def moving_bodies(model: Any) -> list[int]:
    """Bodies whose pose can change: a joint or a mocap body on the path to the world."""
    moving = [False] * model.nbody
    for b in range(1, model.nbody):  # a parent's index is below its child's
        moving[b] = (
            bool(model.body_jntnum[b] > 0)
            or bool(model.body_mocapid[b] >= 0)
            or moving[int(model.body_parentid[b])]
        )
    return [b for b in range(model.nbody) if moving[b]]


def visible_geoms(model: Any) -> Iterator[int]:
    for g in range(model.ngeom):
        if model.geom_group[g] < VISIBLE_GROUPS and rgba(model, "geom", g)[3] > 0:
            yield g


def visible_sites(model: Any) -> Iterator[int]:
    """Sites MuJoCo draws by default (groups 0-2, alpha > 0): Meta-World's goal is one."""
    for i in range(model.nsite):
        if model.site_group[i] < VISIBLE_GROUPS and rgba(model, "site", i)[3] > 0:
            yield i


def rgba(model: Any, what: str, i: int) -> tuple[float, float, float, float]:
    """A geom's or site's colour as MuJoCo draws it: its material's when it keeps the default."""
    color = tuple(float(v) for v in getattr(model, f"{what}_rgba")[i])
    mat = int(getattr(model, f"{what}_matid")[i])
    if mat >= 0 and np.allclose(color, _DEFAULT_RGBA):
        color = tuple(float(v) for v in model.mat_rgba[mat])
    return color  # type: ignore[return-value]


def _transform(stamp: dict[str, int], frame: str, pos: Any, quat: Any) -> dict[str, Any] | None:
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
        return None  # a NaN pose is left out (JSON has no such number)
    return {
        "timestamp": stamp,
        "parent_frame_id": "world",
        "child_frame_id": frame,
        "translation": _vec(pos),
        "rotation": _quat(quat),
    }


_MESHES: dict[str, dict[str, Any]] = {}  # simplified meshes by content (a second for a robot)


class SceneBuilder:
    """The SceneUpdate of a trial (built after its reset) and the transforms it needs every
    step: an entity per moving body (in its frame ``body/<name>``), one per visible site (in
    its frame ``site/<name>``: an env may write a site's place into the data at any step, as
    Meta-World does its goal's after the first), and one per static body (in ``world``, where
    the data has it after the reset)."""

    def __init__(self, model: Any, data: Any) -> None:
        import mujoco

        self.model = model
        moving = set(moving_bodies(model))
        by_frame: dict[str, dict[str, list[Any]]] = {}
        self.bodies: list[tuple[str, int]] = []  # (frame, body) posed every step
        self.sites: list[tuple[str, int]] = []  # (frame, site) posed every step
        for g in visible_geoms(model):
            b = int(model.geom_bodyid[g])
            if b in moving:
                frame = frame_name(model, b)
                pos, quat = np.array(model.geom_pos[g], float), np.array(model.geom_quat[g], float)
                if frame not in by_frame:
                    self.bodies.append((frame, b))
            else:  # placed once, where the data has it after the reset (an env may move a
                # static body at its reset, as Meta-World does its drawer)
                frame = f"static:{frame_name(model, b)}"
                pos, quat = np.array(data.geom_xpos[g], float), np.zeros(4)
                mujoco.mju_mat2Quat(quat, np.array(data.geom_xmat[g], float))
            self._add("geom", g, pos, quat, by_frame.setdefault(frame, _empty()))
        for i in visible_sites(model):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i)
            frame = f"site/{name if name else i}"
            self.sites.append((frame, i))
            self._add("site", i, np.zeros(3), _ONE, by_frame.setdefault(frame, _empty()))
        self.entities = list(by_frame.items())

    def transforms(self, data: Any, stamp: dict[str, int]) -> list[dict[str, Any]]:
        """The world poses of the frames the entities are locked to, from the data."""
        import mujoco

        out = [_transform(stamp, f, data.xpos[b], data.xquat[b]) for f, b in self.bodies]
        for frame, i in self.sites:
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, np.array(data.site_xmat[i], float))
            out.append(_transform(stamp, frame, data.site_xpos[i], quat))
        return [t for t in out if t is not None]

    def update(self, stamp: dict[str, int]) -> dict[str, Any]:
        """The SceneUpdate for a trial starting at `stamp`: the previous trial's entities
        deleted, this trial's added."""
        entities = []
        for frame, prims in self.entities:
            static = frame.startswith("static:")
            entities.append(
                {
                    "timestamp": stamp,
                    "frame_id": "world" if static else frame,
                    "id": frame.removeprefix("static:"),
                    "lifetime": {"sec": 0, "nsec": 0},
                    "frame_locked": not static,
                    "metadata": [],
                    "arrows": [],
                    **prims,
                    "lines": [],
                    "texts": [],
                    "models": [],
                }
            )
        return {"deletions": [{"timestamp": stamp, "type": 1, "id": ""}], "entities": entities}

    def _add(
        self, what: str, g: int, pos: np.ndarray, quat: np.ndarray, prims: dict[str, list[Any]]
    ) -> None:
        import mujoco

        m = self.model
        kind = int(getattr(m, f"{what}_type")[g])
        size = np.array(getattr(m, f"{what}_size")[g], float)
        color = dict(zip("rgba", rgba(m, what, g), strict=True))
        geom = mujoco.mjtGeom
        if kind == geom.mjGEOM_BOX:
            prims["cubes"].append(_shape(pos, quat, 2 * size, color))
        elif kind == geom.mjGEOM_SPHERE:
            prims["spheres"].append(_shape(pos, quat, 2 * size[[0, 0, 0]], color))
        elif kind == geom.mjGEOM_ELLIPSOID:
            prims["spheres"].append(_shape(pos, quat, 2 * size, color))
        elif kind in (geom.mjGEOM_CYLINDER, geom.mjGEOM_CAPSULE):
            r, half = size[0], size[1]
            cylinder = _shape(pos, quat, np.array([2 * r, 2 * r, 2 * half]), color)
            prims["cylinders"].append({**cylinder, "bottom_scale": 1.0, "top_scale": 1.0})
            if kind == geom.mjGEOM_CAPSULE:  # the two caps
                for sign in (1.0, -1.0):
                    cap, _ = _compose(pos, quat, np.array([0.0, 0.0, sign * half]), _ONE)
                    prims["spheres"].append(_shape(cap, quat, np.full(3, 2 * r), color))
        elif kind == geom.mjGEOM_PLANE:
            sx, sy = (s if s > 0 else INFINITE_PLANE for s in size[:2])
            slab, _ = _compose(pos, quat, np.array([0.0, 0.0, -0.0005]), _ONE)
            prims["cubes"].append(_shape(slab, quat, np.array([2 * sx, 2 * sy, 0.001]), color))
        elif kind == geom.mjGEOM_MESH:
            prims["triangles"].append(
                {"pose": _pose(pos, quat), **_mesh(m, int(m.geom_dataid[g])), "color": color}
                | {"colors": []}
            )
        # heightfields, SDFs and flex are not drawn (none in the suites here)


def _mesh(model: Any, mesh: int) -> dict[str, Any]:
    """A mesh's vertices and faces; one of more than MESH_TRIANGLES faces simplified by vertex
    clustering: a vertex per occupied cell of a grid, at the mean of the vertices in it, faces
    that collapse dropped; the cell starts at MESH_GRID and doubles until the mesh has at most
    MESH_TRIANGLES faces."""
    import hashlib

    v0, nv = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
    f0, nf = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
    verts = np.array(model.mesh_vert[v0 : v0 + nv], float)
    faces = np.array(model.mesh_face[f0 : f0 + nf], np.int64)
    key = hashlib.sha256(verts.tobytes() + faces.tobytes()).hexdigest()
    if key not in _MESHES:
        if len(_MESHES) >= 256:
            _MESHES.pop(next(iter(_MESHES)))
        points, tri, cell = verts, faces, MESH_GRID
        while len(tri) > MESH_TRIANGLES:
            points, tri = _cluster(verts, faces, cell)
            cell *= 2
        _MESHES[key] = {
            "points": [_vec(p) for p in points],
            "indices": [int(i) for i in tri.reshape(-1)],
        }
    return _MESHES[key]


def _cluster(verts: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    cells = np.floor(verts / cell).astype(np.int64)
    _, cluster, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    cluster = cluster.reshape(-1)
    centres = np.zeros((len(counts), 3))
    np.add.at(centres, cluster, verts)
    centres /= counts[:, None]
    tri = cluster[faces]
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    _, first = np.unique(np.sort(tri, axis=1), axis=0, return_index=True)
    tri = tri[np.sort(first)]  # each face once, in its winding, in the mesh's order
    used, index = np.unique(tri, return_inverse=True)
    return centres[used], index.reshape(-1, 3)


def _compose(
    pos: np.ndarray, quat: np.ndarray, rel_pos: np.ndarray, rel_quat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    import mujoco

    out_pos = np.zeros(3)
    mujoco.mju_rotVecQuat(out_pos, np.asarray(rel_pos, float), np.asarray(quat, float))
    out_quat = np.zeros(4)
    mujoco.mju_mulQuat(out_quat, np.asarray(quat, float), np.asarray(rel_quat, float))
    return np.asarray(pos, float) + out_pos, out_quat


def _shape(pos: np.ndarray, quat: np.ndarray, size: np.ndarray, color: Any) -> dict[str, Any]:
    return {"pose": _pose(pos, quat), "size": _vec(size), "color": color}


def _pose(pos: np.ndarray, quat: np.ndarray) -> dict[str, Any]:
    return {"position": _vec(pos), "orientation": _quat(quat)}


def _vec(v: Any) -> dict[str, float]:
    return {
        "x": round(float(v[0]), DIGITS),
        "y": round(float(v[1]), DIGITS),
        "z": round(float(v[2]), DIGITS),
    }


def _quat(q: Any) -> dict[str, float]:  # MuJoCo's w x y z -> Foxglove's x y z w
    w, x, y, z = (round(float(c), DIGITS + 1) for c in q)
    return {"x": x, "y": y, "z": z, "w": w}
