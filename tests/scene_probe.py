"""The simulator's own view of a trial, for tests/test_replay_scene.py: it rebuilds one trial of
a scenario, replays recorded actions into a fresh env (no policy: the simulation is deterministic
given the trial's seed and the actions), and at the chosen steps prints the geoms MuJoCo's own
scene builder (`mjv_updateScene`, default options) draws: their world position, rotation
matrix, size, type and colour, as one JSON object. It runs in the main environment or in a
runtime's interpreter (LIBERO), which loads this checkout's evalharness:

    <python> tests/scene_probe.py ADAPTER SCENARIO.toml OVERRIDES_JSON KEY ACTIONS.json STEPS
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's evalharness

import mujoco
import numpy as np

from evalharness.scenarios import key_string, parse_scenario
from evalharness.suites import load_adapter


def drawn(model, data) -> list[dict]:
    scene = mujoco.MjvScene(model, maxgeom=20000)
    mujoco.mjv_updateScene(
        model,
        data,
        mujoco.MjvOption(),
        mujoco.MjvPerturb(),
        mujoco.MjvCamera(),
        mujoco.mjtCatBit.mjCAT_ALL,
        scene,
    )
    out = []
    for i in range(scene.ngeom):
        g = scene.geoms[i]
        if g.objtype not in (mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_SITE):
            continue  # decorations (frames, lights)
        if g.rgba[3] <= 0:  # in the scene but invisible: OpenGL clamps the alpha to 0
            continue  # (robosuite hides its sites by negating their alpha)
        extra = {}
        if g.type == mujoco.mjtGeom.mjGEOM_MESH:  # the mesh's vertices in the world: their box
            mesh = model.geom_dataid[g.objid]
            start, n = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
            world = model.mesh_vert[start : start + n] @ g.mat.reshape(3, 3).T + g.pos
            extra = {"low": world.min(0).tolist(), "high": world.max(0).tolist()}
        out.append(
            {
                **extra,
                "geom": int(g.objid),
                "site": bool(g.objtype == mujoco.mjtObj.mjOBJ_SITE),
                "type": mujoco.mjtGeom(g.type).name,
                "pos": [float(v) for v in g.pos],
                "mat": [float(v) for v in g.mat.reshape(-1)],
                "size": [float(v) for v in g.size],
                "rgba": [float(v) for v in g.rgba],
            }
        )
    return out


def main() -> None:
    adapter, scenario, overrides, key, actions, steps = sys.argv[1:7]
    over = json.loads(overrides)
    plan = parse_scenario(Path(scenario).read_text(), scenario).narrow(
        over.get("tasks"), over.get("episodes"), over.get("trials"), over.get("seed")
    )
    (trial,) = [t for t in plan.trials() if key_string(t.key, t.repeat) == key]
    wanted = {int(s) for s in steps.split(",")}
    suite = load_adapter(adapter)
    env = suite.make_env(trial.key.task, trial.options)
    env.reset(trial)
    model, data = env.mujoco()
    views = {}
    if 0 in wanted:
        views[0] = drawn(model, data)
    for step, action in enumerate(json.loads(Path(actions).read_text()), start=1):
        env.step(np.asarray(action, dtype=np.float64))
        model, data = env.mujoco()
        if step in wanted:
            views[step] = drawn(model, data)
        if step >= max(wanted):
            break
    print(json.dumps({"steps": views}))


if __name__ == "__main__":
    main()
