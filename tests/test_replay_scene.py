"""Seeing a failure (`replay`): the whole MuJoCo scene in Foxglove's 3D panel and an mp4 per
trial. A failed trial of Meta-World and of robosuite (LIBERO's in test_libero.py) is replayed;
its SceneUpdate validates strictly against @foxglove/schemas' published JSON schemas, and its
primitives, placed by the recorded body transforms of the first, a middle and the last step, are
the geoms MuJoCo's own scene builder draws at those steps in a fresh env fed the recorded actions
(position, rotation, size, colour; nothing missing, nothing extra), and a top-down drawing of
both is the same picture (tests/scene_check.py). The mp4 decodes (FFmpeg, through PyAV) to the
frames of the trial at the control rate."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from scene_check import check_replay_scene
from test_node_reader import strict

from evalharness.record.reader import read_run

SUITES = {
    # the oracle cannot finish these in so few steps: failures
    "metaworld": ("pick-place-v3", 30, "corner", 12_500_000),
    "robosuite": ("Lift", 20, "agentview", 50_000_000),
}


def failed_run(tmp_path: Path, cli, adapter: str) -> tuple[Path, Path, str]:
    task, horizon, _, _ = SUITES[adapter]
    scenario = tmp_path / f"{adapter}.toml"
    scenario.write_text(
        f'name = "scene-{adapter}"\nadapter = "{adapter}"\nseed = 3\nepisodes = 1\ntrials = 1\n'
        f'horizon = {horizon}\n[[tasks]]\nname = "{task}"\n'
    )
    run_file = tmp_path / f"{adapter}.mcap"
    proc = cli("run", "--policy", "plugin:oracle", "--suite", str(scenario), "-o", str(run_file),
               "--quiet")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    (key,) = read_run(run_file).trials.query("success == False")["key"]
    return scenario, run_file, key


@pytest.mark.parametrize("adapter", sorted(SUITES))
def test_a_failure_replays_as_the_simulators_scene_and_video(adapter, tmp_path, cli):
    import av
    import jsonschema

    from evalharness.replay import SCHEMAS

    scenario, run_file, key = failed_run(tmp_path, cli, adapter)
    _, horizon, camera, step_ns = SUITES[adapter]
    videos = tmp_path / "videos"
    out = tmp_path / "failure.mcap"
    proc = cli("replay", str(run_file), "--failures", "-o", str(out), "--video", str(videos),
               "--camera-size", "64")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "wrote 1 videos to" in proc.stdout

    # the scene: once per trial, Foxglove's schema exactly, strictly valid
    with open(out, "rb") as fh:
        scenes = [
            (schema, json.loads(message.data))
            for schema, channel, message in make_reader(fh).iter_messages()
            if channel.topic == "/replay/scene"
        ]
    assert len(scenes) == 1
    schema, scene = scenes[0]
    assert schema.name == "foxglove.SceneUpdate"
    assert json.loads(schema.data) == SCHEMAS["foxglove.SceneUpdate"]
    jsonschema.validate(scene, strict(SCHEMAS["foxglove.SceneUpdate"]))
    # bounded: the geometry once (Meta-World's 0.2 MB, robosuite's 1.5), poses of 4-7 KB a step
    assert len(json.dumps(scene, separators=(",", ":"))) < 1_600_000
    with open(out, "rb") as fh:
        tf = [len(m.data) for _, c, m in make_reader(fh).iter_messages() if c.topic == "/replay/tf"]
    assert len(tf) == horizon + 1 and max(tf) < 7_000
    kinds = {k for e in scene["entities"] for k in ("cubes", "cylinders", "triangles") if e[k]}
    assert kinds == {"cubes", "cylinders", "triangles"}  # a table, a robot of meshes, objects

    # placed by the recorded transforms, it is what MuJoCo draws, at three steps
    checked = check_replay_scene(out, key, scenario, {}, adapter)
    assert checked["steps"] == [0, horizon // 2, horizon]

    # the layout beside it: every panel on a topic of this file, of the schema it shows
    layout = json.loads((tmp_path / "failure.layout.json").read_text())
    check_layout(layout, out, camera, 4 if adapter == "metaworld" else 7)

    # the video: the trial's frames (the reset's, then a step's), upright, at the control rate
    (video,) = videos.glob("*.mp4")
    stem = key.replace("/", "_")
    assert video.name == f"{stem}-{camera}-failure.mp4"
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        rate = stream.average_rate
    assert len(frames) == horizon + 1 and frames[0].shape == (64, 64, 3)
    assert rate == 1_000_000_000 / step_ns
    jpeg = _camera_frames(out, camera)
    assert len(jpeg) == len(frames)
    for i in (0, horizon // 2, horizon):  # the video's frame is the replay file's (both lossy)
        assert np.abs(frames[i].astype(int) - jpeg[i].astype(int)).mean() < 6


def _camera_frames(path: Path, camera: str) -> list[np.ndarray]:
    import base64
    import io

    from PIL import Image

    with open(path, "rb") as fh:
        return [
            np.asarray(Image.open(io.BytesIO(base64.b64decode(json.loads(m.data)["data"]))))
            for _, c, m in make_reader(fh).iter_messages()
            if c.topic == f"/replay/camera/{camera}"
        ]


def check_layout(layout: dict, replay: Path, camera: str, action_dim: int) -> None:
    with open(replay, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {
            channel.topic: summary.schemas[channel.schema_id].name
            for channel in summary.channels.values()
        }
    panels = layout["configById"]

    def leaves(node):  # the panels the layout tree shows
        return (
            [node] if isinstance(node, str) else [*leaves(node["first"]), *leaves(node["second"])]
        )

    assert sorted(leaves(layout["layout"])) == sorted(panels)
    three_d = panels["3D!scene"]
    assert three_d["followTf"] == "world"
    assert {schemas[t] for t in three_d["topics"]} == {
        "foxglove.SceneUpdate",
        "foxglove.FrameTransforms",
    }
    assert panels["Image!camera"]["imageMode"]["imageTopic"] == f"/replay/camera/{camera}"
    assert schemas[f"/replay/camera/{camera}"] == "foxglove.CompressedImage"
    assert schemas[panels["RosOut!log"]["topicToRender"]] == "foxglove.Log"
    assert panels["RawMessages!trial"]["topicPath"] == "/evalharness/trial" in schemas
    plotted = [p["value"] for p in panels["Plot!action"]["paths"]]
    assert plotted == [f"/replay/action.values[{i}]" for i in range(action_dim)]
    assert schemas["/replay/action"] == "evalharness.Values"


def test_the_shipped_layout_is_the_one_replay_writes_for_meta_world():
    from conftest import ROOT

    from evalharness.foxglove_layout import layout

    shipped = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    assert shipped == layout("metaworld", ["corner"], 4)


def test_view_serves_the_file_with_ranges_and_cors_on_loopback(tmp_path, cli):
    """`evalharness view` serves one file as Foxglove's remote-file source needs it: HEAD,
    ranges (206, Content-Range; suffix and open ranges; 416 past the end), the CORS preflight a
    public page needs for a loopback address; only under the printed token's path; Ctrl-C
    stops it with 130. The file read back in 1 MiB ranges is the file, and MCAP reads it."""
    import io
    import signal
    import subprocess
    import sys
    import urllib.error
    import urllib.parse
    import urllib.request

    run = cli("run", "--policy", "plugin:oracle", "--suite", "smoke", "--episodes", "1",
              "--trials", "1", "-o", "run.mcap", "--quiet", cwd=tmp_path)  # fmt: skip
    assert run.returncode == 0, run.stderr
    rep = cli("replay", "run.mcap", "--all", "-o", "replay.mcap", cwd=tmp_path)
    assert rep.returncode == 0, rep.stderr
    assert "evalharness view replay.mcap" in rep.stdout
    data = (tmp_path / "replay.mcap").read_bytes()
    server = subprocess.Popen(
        [sys.executable, "-m", "evalharness", "view", "replay.mcap"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        first = server.stdout.readline()
        url = first.split(" at ")[1].strip()
        parts = urllib.parse.urlsplit(url)
        assert parts.hostname == "127.0.0.1" and len(parts.path.split("/")[1]) >= 20
        opener = server.stdout.readline()
        assert opener.startswith("open in Foxglove: https://app.foxglove.dev/?ds=remote-file&")
        assert urllib.parse.parse_qs(urllib.parse.urlsplit(opener.split(": ", 1)[1]).query)[
            "ds.url"
        ] == [url]
        assert "layout: Layouts > Import from file > replay.layout.json" in server.stdout.readline()

        def fetch(method="GET", headers=None, target=url):
            request = urllib.request.Request(target, method=method, headers=headers or {})
            try:
                with urllib.request.urlopen(request, timeout=10) as response:
                    return response.status, dict(response.headers), response.read()
            except urllib.error.HTTPError as exc:
                return exc.code, dict(exc.headers), b""

        status, headers, body = fetch("HEAD")
        assert status == 200 and headers["Accept-Ranges"] == "bytes"
        assert int(headers["Content-Length"]) == len(data) and body == b""
        status, headers, body = fetch(headers={"Range": "bytes=0-7"})
        assert status == 206 and body == data[:8] == b"\x89MCAP0\r\n"
        assert headers["Content-Range"] == f"bytes 0-7/{len(data)}"
        assert headers["Access-Control-Allow-Origin"] == "*"
        assert fetch(headers={"Range": "bytes=-16"})[2] == data[-16:]
        assert fetch(headers={"Range": f"bytes={len(data) - 5}-"})[2] == data[-5:]
        assert fetch(headers={"Range": f"bytes={len(data)}-"})[0] == 416
        pieces, start = [], 0
        while start < len(data):
            end = start + (1 << 20) - 1
            pieces.append(fetch(headers={"Range": f"bytes={start}-{end}"})[2])
            start = end + 1
        assert b"".join(pieces) == data
        status, headers, _ = fetch(
            "OPTIONS",
            {"Origin": "https://app.foxglove.dev", "Access-Control-Request-Method": "GET",
             "Access-Control-Request-Headers": "range",
             "Access-Control-Request-Private-Network": "true"},
        )  # fmt: skip
        assert status == 204 and headers["Access-Control-Allow-Private-Network"] == "true"
        assert "Range" in headers["Access-Control-Allow-Headers"]
        assert "Content-Range" in headers["Access-Control-Expose-Headers"]
        wrong = url.replace(parts.path.split("/")[1], "x" * 22)
        assert fetch(target=wrong)[0] == 404
        assert fetch(target=url.rsplit("/", 1)[0] + "/run.mcap")[0] == 404
        reader = make_reader(io.BytesIO(b"".join(pieces)))
        assert sum(1 for _ in reader.iter_messages()) > 10
    finally:
        server.send_signal(signal.SIGINT)
        _, err = server.communicate(timeout=20)
    assert server.returncode == 130 and "stopped by SIGINT" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--all", "--video", "v", "--camera-size", "33"], "needs an even --camera-size"),
        (["--all"], "choose where to write: -o REPLAY.mcap, --video DIR, or both"),
    ],
)
def test_video_bad_input_is_one_line_and_exit_2(args, message, tmp_path, cli):
    run = cli("run", "--policy", "plugin:oracle", "--suite", "smoke", "--episodes", "1",
              "--trials", "1", "-o", "run.mcap", "--quiet", cwd=tmp_path)  # fmt: skip
    assert run.returncode == 0, run.stderr
    proc = cli("replay", "run.mcap", *args, cwd=tmp_path)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "v").exists()


def test_an_existing_video_of_the_trial_needs_force(tmp_path, cli):
    run = cli("run", "--policy", "plugin:oracle", "--suite", "smoke", "--episodes", "1",
              "--trials", "1", "--tasks", "reach-v3", "-o", "run.mcap", "--quiet",
              cwd=tmp_path)  # fmt: skip
    assert run.returncode == 0, run.stderr
    first = cli("replay", "run.mcap", "--all", "--video", "v", "--camera-size", "32", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    (video,) = (tmp_path / "v").glob("*.mp4")
    assert video.name == "smoke_reach-v3_0_0-corner-success.mp4"
    assert (tmp_path / "v" / "replay.mcap").exists()  # -o defaults to DIR/replay.mcap
    again = cli("replay", "run.mcap", "--all", "-o", "other.mcap", "--video", "v", cwd=tmp_path)
    assert again.returncode == 2 and f"{video.name} already exists" in again.stderr
    forced = cli("replay", "run.mcap", "--all", "-o", "other.mcap", "--video", "v",
                 "--camera-size", "32", "--force", cwd=tmp_path)  # fmt: skip
    assert forced.returncode == 0, forced.stderr
    assert [p.name for p in (tmp_path / "v").glob("*.mp4")] == [video.name]


SHAPES = """
<mujoco>
  <asset>
    <mesh name="ball" vertex="{vertex}" face="{face}"/>
    <material name="red" rgba="0.9 0.1 0.1 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="crate" type="box" size="0.1 0.2 0.05" pos="0.5 0 0.05" material="red"/>
    <site name="marker" type="sphere" size="0.02" pos="0 0.5 0.3" rgba="0 1 0 1"/>
    <site name="ghost" type="sphere" size="0.02" rgba="1 0 0 -1"/>
    <site name="grouped" type="sphere" size="0.02" rgba="1 0 0 1" group="4"/>
    <geom name="hidden" type="box" size="0.1 0.1 0.1" group="3"/>
    <geom name="clear" type="box" size="0.1 0.1 0.1" rgba="1 1 1 0"/>
    <body name="arm" pos="0 0 0.5">
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <geom name="link" type="capsule" fromto="0 0 0 0.3 0 0" size="0.03"/>
      <geom name="egg" type="ellipsoid" size="0.05 0.03 0.02" pos="0.3 0 0"/>
      <geom name="can" type="cylinder" size="0.04 0.06" pos="0 0.2 0" euler="30 0 0"/>
      <geom name="knob" type="sphere" size="0.025" pos="0 -0.2 0"/>
      <geom name="ball" type="mesh" mesh="ball" pos="0.1 0.1 0.1"/>
      <site name="tip" type="box" size="0.01 0.01 0.01" pos="0.35 0 0" rgba="0 0 1 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def _uv_sphere(rings: int = 30, segments: int = 40, radius: float = 0.05):
    verts = [(0.0, 0.0, radius), (0.0, 0.0, -radius)]
    for i in range(1, rings):
        theta = np.pi * i / rings
        for j in range(segments):
            phi = 2 * np.pi * j / segments
            verts.append(
                (radius * np.sin(theta) * np.cos(phi), radius * np.sin(theta) * np.sin(phi),
                 radius * np.cos(theta))
            )  # fmt: skip
    faces = []
    ring = lambda i, j: 2 + (i - 1) * segments + j % segments  # noqa: E731
    for j in range(segments):
        faces.append((0, ring(1, j), ring(1, j + 1)))
        faces.append((1, ring(rings - 1, j + 1), ring(rings - 1, j)))
        for i in range(1, rings - 1):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j + 1), ring(i + 1, j)
            faces += [(a, d, c), (a, c, b)]
    return np.array(verts), np.array(faces)


def test_every_geom_type_becomes_its_primitive_and_moves_with_its_frame():
    """A model of every shape the suites may have (an infinite plane, a box with a material, a
    capsule, an ellipsoid, a tilted cylinder, a sphere, a mesh of 2,400 faces, sites on a static
    and on a moving body; a hidden group, a transparent geom, a site hidden robosuite's way by a
    negative alpha and one in a hidden group): the scene, placed by its own
    transforms, is what MuJoCo's scene builder draws, before and after the arm turns."""
    import mujoco
    from scene_check import check_step
    from scene_probe import drawn

    from evalharness.replay_scene import MESH_TRIANGLES, SceneBuilder

    verts, faces = _uv_sphere()
    assert len(faces) > 2 * MESH_TRIANGLES
    model = mujoco.MjModel.from_xml_string(
        SHAPES.format(
            vertex=" ".join(f"{v:.6f}" for v in verts.ravel()),
            face=" ".join(str(i) for i in faces.ravel()),
        )
    )
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    scene = SceneBuilder(model, data)
    stamp = {"sec": 0, "nsec": 0}
    update = json.loads(json.dumps(scene.update(stamp)))  # as the file has it
    by_id = {e["id"]: e for e in update["entities"]}
    assert set(by_id) == {"body/world", "body/arm", "site/marker", "site/tip"}
    floor = by_id["body/world"]["cubes"][0]
    assert floor["size"] == {"x": 10.0, "y": 10.0, "z": 0.001}  # an infinite plane: 10 m
    arm = by_id["body/arm"]
    assert (len(arm["cylinders"]), len(arm["spheres"]), len(arm["triangles"])) == (2, 4, 1)
    assert len(arm["triangles"][0]["indices"]) // 3 <= MESH_TRIANGLES
    crate = by_id["body/world"]["cubes"][1]["color"]  # the material's colour (float32)
    assert [crate[c] for c in "rgba"] == pytest.approx([0.9, 0.1, 0.1, 1.0], abs=1e-7)
    for angle in (0.0, 0.7, -1.9):  # the arm turns: its entities follow its frame
        data.qpos[0] = angle
        mujoco.mj_forward(model, data)
        transforms = json.loads(json.dumps(scene.transforms(data, stamp)))
        assert {t["child_frame_id"] for t in transforms} == {"body/arm", "site/marker", "site/tip"}
        check_step(update, transforms, drawn(model, data))


def test_video_names_sort_by_trial_and_show_the_outcome():
    from evalharness.replay_video import outcome, video_name

    assert video_name("libero-10/put_both/3/1", "agentview", "failure") == (
        "libero-10_put_both_3_1-agentview-failure.mp4"
    )
    assert video_name("mt10/reach-v3/0/2#3", "corner", "success") == (
        "mt10_reach-v3_0_2_r3-corner-success.mp4"
    )
    assert video_name("a b/c:d/0/0", "x", "error") == "a-b_c-d_0_0-x-error.mp4"
    assert [outcome(*o) for o in [("ok", True), ("ok", False), ("timeout", False), ("error", False)]] == [
        "success", "failure", "timeout", "error"
    ]  # fmt: skip
