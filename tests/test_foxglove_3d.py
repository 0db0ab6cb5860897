"""A replay file as Foxglove's own 3D panel draws it.

tests/node/foxglove3d/render.mjs opens the replay in Foxglove Studio (@foxglove/studio-base's
prebuilt app, pinned in tests/node/foxglove3d/package-lock.json) in headless Chromium, with the
3D panel of the layout `replay` writes, and takes a PNG of the panel. The scene's own saturated
material colours (the Sawyer's red links, the drawer's green) must cover a sizeable part of the
picture, and must not when the same file without /replay/scene is drawn: then Studio draws the
grid and the frames' axes of /replay/tf only. Studio must report no problem with any topic
of the file. It needs node, Chromium (/usr/bin/chromium) and
`npm ci --prefix tests/node/foxglove3d`; without them these tests fail (they are never skipped).
"""

from __future__ import annotations

import colorsys
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

ROOT = Path(__file__).resolve().parents[1]
NODE_DIR = ROOT / "tests" / "node" / "foxglove3d"
SCRIPT = NODE_DIR / "render.mjs"
STUDIO = NODE_DIR / "node_modules" / "@foxglove" / "studio-base" / "package.json"
STUDIO_VERSION = "1.48.0"
INSTALL = "npm ci --prefix tests/node/foxglove3d"
CHROMIUM = "/usr/bin/chromium"
STEPS = 12  # Meta-World steps are 12.5 ms of simulation time
SEEK = 0.1  # seconds into the replay: step 8
GRID_COLOUR = "#248eff"  # the layout's grid (at 25% opacity)


def _node() -> str:
    node = shutil.which("node")
    if node is None:
        pytest.fail(f"node (Node.js >= 18) is not on PATH: install it, then run `{INSTALL}`")
    if not STUDIO.is_file():
        pytest.fail(f"{STUDIO.parent} is missing: run `{INSTALL}` from the repo root")
    version = json.loads(STUDIO.read_text())["version"]
    if version != STUDIO_VERSION:
        pytest.fail(f"@foxglove/studio-base {version} is installed, the lock pins"
                    f" {STUDIO_VERSION}: run `{INSTALL}` from the repo root")  # fmt: skip
    if not Path(CHROMIUM).is_file():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium")
    return node


def render(replay: Path, out: Path, layout: Path) -> dict:
    proc = subprocess.run(
        [_node(), str(SCRIPT), str(replay), str(out), "--layout", str(layout),
         "--time", str(SEEK), "--size", "960x640", "--chromium", CHROMIUM],
        cwd=ROOT, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert out.is_file() and result["png"] == str(out)
    return result


def without_topic(src: Path, dst: Path, topic: str) -> None:
    """A copy of `src` without the messages (and channel) of `topic`."""
    with src.open("rb") as f_in, dst.open("wb") as f_out:
        reader = make_reader(f_in)
        writer = Writer(f_out)
        writer.start(profile="", library="evalharness tests")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic == topic:
                continue
            if channel.id not in channels:
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(
                        schema.name, schema.encoding, schema.data
                    )
                channels[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schemas[schema.id] if schema is not None else 0,
                    dict(channel.metadata),
                )
            writer.add_message(
                channels[channel.id], message.log_time, message.data, message.publish_time
            )
        writer.finish()


def scene_colours(replay: Path) -> dict[str, tuple[float, float, float]]:
    """The colour of each entity's triangles in the replay's first SceneUpdate."""
    with replay.open("rb") as f:
        _, _, message = next(make_reader(f).iter_messages(topics=["/replay/scene"]))
    colours = {}
    for entity in json.loads(message.data)["entities"]:
        for triangles in entity["triangles"]:
            c = triangles["color"]
            colours.setdefault(entity["id"], (c["r"], c["g"], c["b"]))
    return colours


def coverage(
    png: Path, rgb: tuple[float, float, float], saturation: float | None = None, lit: float = 0.15
) -> float:
    """The fraction of the picture's pixels of `rgb`'s hue, about as saturated (lit or shaded:
    Studio lights the scene, so values vary but the hue of a saturated material stays);
    `saturation`: the least saturation counted (default half of `rgb`'s)."""
    from PIL import Image

    pixels = np.asarray(Image.open(png).convert("RGB"), dtype=float) / 255.0
    mx, mn = pixels.max(-1), pixels.min(-1)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-9), 0.0)
    r, g, b = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    delta = np.maximum(mx - mn, 1e-9)
    hue = (
        np.select(
            [mx == r, mx == g],
            [((g - b) / delta) % 6, (b - r) / delta + 2],
            (r - g) / delta + 4,
        )
        * 60.0
    )
    h, s, _ = colorsys.rgb_to_hsv(*rgb)
    assert s >= 0.3, f"{rgb} is not a saturated colour"
    near = np.abs((hue - h * 360.0 + 180.0) % 360.0 - 180.0) < 10.0
    least = 0.5 * s if saturation is None else saturation
    return float((near & (sat >= least) & (mx > lit)).mean())


def test_foxglove_studio_draws_the_replayed_scene(tmp_path, cli):
    scenario = tmp_path / "drawer.toml"
    scenario.write_text(
        'name = "foxglove-3d"\nadapter = "metaworld"\nseed = 1\nepisodes = 1\ntrials = 1\n'
        f'horizon = {STEPS}\n[[tasks]]\nname = "drawer-close-v3"\n'
    )
    run_file = tmp_path / "run.mcap"
    proc = cli("run", "--policy", "plugin:random", "--suite", str(scenario), "-o", str(run_file),
               "--quiet", "--workers", "1")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    replay = tmp_path / "replay.mcap"
    proc = cli("replay", str(run_file), "--all", "-o", str(replay))
    assert proc.returncode == 0, proc.stderr
    layout = tmp_path / "replay.layout.json"
    bare = tmp_path / "bare.mcap"
    without_topic(replay, bare, "/replay/scene")

    shot, bare_shot = tmp_path / "scene.png", tmp_path / "bare.png"
    result = render(replay, shot, layout)
    bare_result = render(bare, bare_shot, layout)
    assert result["time"] == bare_result["time"] == f"{SEEK:.9f}"  # Studio seeked there
    # Studio reads every topic of the file: no player problem (a schema it cannot read drops
    # its topic, e.g. an array item typed ["number", "null"]), no page or console error
    assert result["errors"] == [], result["errors"]
    assert bare_result["errors"] == [], bare_result["errors"]

    colours = scene_colours(replay)
    arm, drawer = colours["body/right_l1"], colours["body/drawercase_link"]
    for rgb, least in ((arm, 0.02), (drawer, 0.01)):
        drawn, bare_drawn = coverage(shot, rgb), coverage(bare_shot, rgb)
        assert drawn >= least, (rgb, drawn)
        assert bare_drawn < 0.1 * least, (rgb, bare_drawn)
    # the bare picture is Studio's drawing too, not an empty page: the grid (the layout's
    # light blue) and the axes of the recorded frames are there
    grid = tuple(int(GRID_COLOUR[i : i + 2], 16) / 255 for i in (1, 3, 5))  # drawn translucent
    assert coverage(bare_shot, grid, saturation=0.1) > 0.01
