"""The LeRobot side of `export --lerobot` (runs in the LeRobot runtime): episodes (.npz files
written by `evalharness.export`) into a LeRobotDataset, with LeRobot's own writer.

Features, as LeRobot's Meta-World datasets and env name them: ``observation.image`` (an image
feature: PNG frames in the dataset's parquet files, no video encoding), ``observation.state``
(4 float32: the hand's position and the gripper opening), ``action`` (4 float32), and
``next.success`` / ``next.done`` (bool). Each episode's task is the trial's instruction.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def features(height: int, width: int) -> dict[str, dict]:
    return {
        "observation.image": {
            "dtype": "image",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {
            "dtype": "float32",
            "shape": (4,),
            "names": ["hand_x", "hand_y", "hand_z", "gripper"],
        },
        "action": {
            "dtype": "float32",
            "shape": (4,),
            "names": ["dx", "dy", "dz", "gripper"],
        },
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }


def write_main(argv: list[str]) -> None:
    """argv: LISTING.json (the episode files, in order), OUT_DIR, REPO_ID, FPS."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    listing, out, repo_id, fps = argv
    episodes = [Path(p) for p in json.loads(Path(listing).read_text())]
    if not episodes:
        raise SystemExit("no episodes to write")
    first = np.load(episodes[0])
    height, width = first["image"].shape[1:3]
    dataset = LeRobotDataset.create(
        repo_id,
        int(fps),
        features(int(height), int(width)),
        root=out,
        robot_type="sawyer",
        use_videos=False,
    )
    frames = 0
    for path in episodes:
        data = np.load(path)
        task = json.loads(str(data["meta"]))["task"]
        for t in range(data["action"].shape[0]):
            dataset.add_frame(
                {
                    "observation.image": data["image"][t],
                    "observation.state": data["state"][t],
                    "action": data["action"][t],
                    "next.success": data["success"][t : t + 1],
                    "next.done": data["done"][t : t + 1],
                    "task": task,
                }
            )
            frames += 1
        dataset.save_episode()
    dataset.finalize()
    print(
        f"{len(episodes)} episodes, {frames} frames at {fps} fps: LeRobotDataset {repo_id} in {out}"
    )
    sys.stdout.flush()
