"""A Foxglove layout for replay files: the 3D panel on the whole scene (``/replay/scene``, the
body poses of ``/replay/tf``, in frame ``world``), the camera, the log, a plot of the action and
the trial record's raw message. `replay` writes one beside each replay file, for its suite's
cameras and action size; Foxglove imports it from Layouts > Import from file (Lichtblick the
same). The panel configurations are Foxglove's own keys (3D, Image, RosOut is its Log panel,
Plot, RawMessages)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# where the 3D panel looks (the table the robot works on), per adapter
TARGETS = {
    "metaworld": [0.0, 0.6, 0.05],
    "robosuite": [0.0, 0.0, 0.85],
    "libero": [0.0, 0.0, 0.9],
}
# the floor's height, where the grid lies (Meta-World's table top is at z = 0, its floor below)
FLOORS = {"metaworld": -0.91}
PLOTTED = 7  # action dimensions plotted at most


def layout(adapter: str, cameras: Sequence[str], action_dim: int) -> dict[str, Any]:
    panels: dict[str, Any] = {
        "3D!scene": {
            "followMode": "follow-none",
            "followTf": "world",
            "cameraState": {
                "distance": 2.0,
                "perspective": True,
                "phi": 55.0,
                "thetaOffset": 135.0,
                "target": [0.0, 0.0, 0.0],
                "targetOffset": TARGETS.get(adapter, [0.0, 0.0, 0.0]),
                "targetOrientation": [0.0, 0.0, 0.0, 1.0],
                "fovy": 45.0,
                "near": 0.01,
                "far": 100.0,
            },
            # transforms preloaded: seeking shows the poses at once; the bodies' axes small, and
            # no line from every body to its parent (all are children of world: lines to the
            # robot's base would cross the arm)
            "scene": {
                "meshUpAxis": "z_up",
                "transforms": {
                    "enablePreloading": True,
                    "showLabel": False,
                    "axisScale": 0.15,
                    "lineWidth": 0,
                },
            },
            "topics": {"/replay/scene": {"visible": True}, "/replay/tf": {"visible": True}},
            "layers": {
                "grid": {
                    "visible": True,
                    "layerId": "foxglove.Grid",
                    "instanceId": "grid",
                    "frameId": "world",
                    "size": 4,
                    "divisions": 20,
                    "lineWidth": 1,
                    "color": "#248eff40",
                    "position": [0, 0, FLOORS.get(adapter, 0.0)],
                    "rotation": [0, 0, 0],
                }
            },
        },
        "RosOut!log": {"topicToRender": "/replay/log", "searchTerms": [], "minLogLevel": 1},
        "Plot!action": {
            "paths": [
                {
                    "value": f"/replay/action.values[{i}]",
                    "enabled": True,
                    "timestampMethod": "receiveTime",
                    "label": f"action[{i}]",
                }
                for i in range(min(action_dim, PLOTTED))
            ],
            "showLegend": True,
            "showXAxisLabels": True,
            "showYAxisLabels": True,
            "isSynced": True,
            "xAxisVal": "timestamp",
        },
        "RawMessages!trial": {
            "topicPath": "/evalharness/trial",
            "diffEnabled": False,
            "diffMethod": "custom",
            "diffTopicPath": "",
            "showFullMessageForDiff": False,
            "expansion": "all",
        },
    }
    side: Any = {
        "direction": "column",
        "first": "Plot!action",
        "second": {
            "direction": "row",
            "first": "RosOut!log",
            "second": "RawMessages!trial",
            "splitPercentage": 50,
        },
        "splitPercentage": 50,
    }
    if cameras:
        panels["Image!camera"] = {"imageMode": {"imageTopic": f"/replay/camera/{cameras[0]}"}}
        side = {
            "direction": "column",
            "first": "Image!camera",
            "second": side,
            "splitPercentage": 45,
        }
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {"direction": "row", "first": "3D!scene", "second": side, "splitPercentage": 60},
    }


def layout_path(replay: Path) -> Path:
    """The layout written beside a replay file: failures.mcap -> failures.layout.json."""
    return replay.with_name(replay.stem + ".layout.json")


def write_layout(replay: Path, adapter: str, cameras: Sequence[str], action_dim: int) -> Path:
    path = layout_path(replay)
    path.write_text(json.dumps(layout(adapter, cameras, action_dim), indent=2) + "\n")
    return path
