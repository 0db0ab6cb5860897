"""Observation tokens for Meta-World, from the 39-d goal-observable state vector.

Points: end effector (obs[0:3]), object 1 (obs[4:7]), object 2 (obs[11:14]), goal (obs[36:39]).

* visual tokens, shape (4, 7): each point projected by a fixed pinhole camera into normalised
  image coordinates (u, v): what a camera sees, without depth; plus the gripper opening
  (end-effector token only) and a one-hot point type;
* geometric tokens, shape (4, 8): the 3D positions (+ the same extra features), standing in for a
  geometric foundation model's reconstruction; ``noise_std`` (metres) adds Gaussian
  reconstruction error drawn from the trial's noise generator.
"""

from __future__ import annotations

import numpy as np

N_POINTS = 4
VISUAL_DIM = 7  # u, v, gripper, one-hot(4)
GEOMETRIC_DIM = 8  # x, y, z, gripper, one-hot(4)
_SLICES = (slice(0, 3), slice(4, 7), slice(11, 14), slice(36, 39))

# A camera in front of and above the table, looking at its centre.
CAMERA_POS = np.array([0.0, -0.15, 0.75])
CAMERA_TARGET = np.array([0.0, 0.7, 0.05])
FOCAL = 1.2


def _camera_rotation() -> np.ndarray:
    forward = CAMERA_TARGET - CAMERA_POS
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.stack([right, up, forward])  # rows: camera x, y, z (depth) axes


_ROT = _camera_rotation()


def points(obs: np.ndarray) -> np.ndarray:
    """The four 3D points of a Meta-World observation, shape (4, 3)."""
    obs = np.asarray(obs, dtype=np.float64)
    if obs.shape != (39,):
        raise ValueError(f"expected a 39-d Meta-World observation, got shape {obs.shape}")
    return np.stack([obs[s] for s in _SLICES])


def project(xyz: np.ndarray) -> np.ndarray:
    """Pinhole projection of points (N, 3) to image coordinates (N, 2); depth is dropped."""
    cam = (xyz - CAMERA_POS) @ _ROT.T
    depth = np.maximum(cam[:, 2], 1e-3)
    return FOCAL * cam[:, :2] / depth[:, None]


def _extra(obs: np.ndarray) -> np.ndarray:
    extra = np.zeros((N_POINTS, 5))  # gripper opening, point-type one-hot
    extra[0, 0] = obs[3]
    extra[np.arange(N_POINTS), 1 + np.arange(N_POINTS)] = 1.0
    return extra


def visual_tokens(obs: np.ndarray) -> np.ndarray:
    """(4, 7): image coordinates (u, v), gripper opening, point-type one-hot."""
    obs = np.asarray(obs, dtype=np.float64)
    return np.concatenate([project(points(obs)), _extra(obs)], axis=1)


def geometric_tokens(
    obs: np.ndarray, noise_std: float = 0.0, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, float]:
    """(4, 8) tokens holding 3D positions (with reconstruction noise), and the RMSE of that
    noise in metres (0 when noise_std is 0)."""
    obs = np.asarray(obs, dtype=np.float64)
    xyz = points(obs)
    rmse = 0.0
    if noise_std > 0:
        if rng is None:
            raise ValueError("geometric noise needs the trial's noise generator")
        err = rng.normal(0.0, noise_std, size=xyz.shape)
        xyz = xyz + err
        rmse = float(np.sqrt(np.mean(err**2)))
    return np.concatenate([xyz, _extra(obs)], axis=1), rmse
