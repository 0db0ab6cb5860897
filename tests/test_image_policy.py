"""The image reference policy (`plugin:image_flow`), trained and evaluated with the README's
commands word for word: it learns from camera frames (success above zero), its trials are the
same in-process and behind the policy service, and it refuses what it cannot read."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import numpy as np
import pytest
from test_new_user import _readme_block_commands, one_line_error

from evalharness.record.reader import read_run

pytest.importorskip("torch")
pytest.importorskip("metaworld")

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
KEY = ["task", "episode", "trial"]


def _readme_command(program: str, needle: str) -> list[str]:
    (line,) = [c for c in _readme_block_commands(README, program) if needle in c]
    return shlex.split(line)[1:]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The README's training command, run in a fresh directory (about a minute)."""
    import subprocess

    cwd = tmp_path_factory.mktemp("image")
    args = _readme_command("evalharness-train", "--policy image_flow")
    proc = subprocess.run(
        [sys.executable, "-m", "evalharness", "train", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr
    return cwd


def _outcomes(path: Path) -> list[tuple]:
    t = read_run(path).trials.sort_values(KEY)
    return list(
        zip(
            *(t[c] for c in [*KEY, "status", "success", "steps", "metric.obj_to_target"]),
            strict=True,
        )
    )


def test_the_readmes_image_policy_learns_and_is_the_same_in_process_and_served(trained, cli):
    import torch

    run = _readme_command("evalharness run", "plugin:image_flow")
    assert "--policy-service" in run and run[run.index("--workers") + 1] == "2"
    served = cli(*run, "--quiet", cwd=trained)
    assert served.returncode == 0, served.stderr
    out = trained / run[run.index("--output") + 1]
    info = read_run(out).info
    assert info["service"]["mode"] == "policy-service" and info["service"]["batching"]["batched"]
    data = torch.load(
        trained / "ckpts-image/image_flow/epoch_40.pt", map_location="cpu", weights_only=False
    )
    assert data["config"]["camera"] == "corner" and data["config"]["image_size"] == 64
    trials = read_run(out).trials
    assert set(trials["status"]) == {"ok"} and len(trials) == 12
    rates = trials.groupby("task")["success"].mean()
    assert rates.max() > 0, rates  # it learned something from the frames
    # in-process, one worker: the very same trials, to the final object distance
    at = run.index("--policy-service")
    alone = [*run[:at], *run[at + 1 :]]
    alone[alone.index("--workers") + 1] = "1"
    alone[alone.index("--output") + 1] = "runs/image-alone.mcap"
    proc = cli(*alone, "--quiet", cwd=trained)
    assert proc.returncode == 0, proc.stderr
    assert _outcomes(trained / "runs/image-alone.mcap") == _outcomes(out)
    # the trials of one scene differ (the policy's noise from ctx.noise matters) ...
    assert len({(t[4], t[5]) for t in _outcomes(out)}) > 2


def test_the_image_policy_sees_the_frames_it_is_given(trained):
    """The same state with another camera frame gives another action: the frame is read (a
    negative control against a policy that ignores its images)."""
    from evalharness.policies import ActRequest, TrialContext
    from evalharness.policies.learned.plugin import ImageFlow

    policy = ImageFlow(str(trained / "ckpts-image/image_flow/epoch_40.pt"))
    ctx = TrialContext(
        "metaworld-mt10-cameras", "metaworld", "drawer-close-v3", 0, 0, "", 1, 2,
        np.random.default_rng(0), -np.ones(4), np.ones(4), 500,
        {"camera_obs": True, "cameras": ["corner"], "camera_size": 64},
    )  # fmt: skip
    state = np.zeros(39)
    frames = np.random.default_rng(1).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    acts = []
    for frame in frames:
        ctx2 = TrialContext(**{**ctx.__dict__, "noise": np.random.default_rng(0)})
        req = ActRequest(ctx2, {"state": state, "corner_image": frame}, {})
        acts.append(policy.act_batch([req])[0])
    assert acts[0].shape == (4, 4) and not np.allclose(acts[0], acts[1])
    # ... and a frame alone or batched with others gives the same chunk (fixed blocks)
    mixed = [
        ActRequest(
            TrialContext(**{**ctx.__dict__, "noise": np.random.default_rng(0)}),
            {"state": state, "corner_image": f},
            {},
        )
        for f in (frames[0], frames[1], frames[0])
    ]
    batch = policy.act_batch(mixed)
    assert np.array_equal(batch[0], acts[0]) and np.array_equal(batch[1], acts[1])


def test_the_image_policy_refuses_what_it_cannot_read(trained, cli):
    ckpt = str(trained / "ckpts-image/image_flow/epoch_40.pt")
    base = ["run", "--policy", "plugin:image_flow", "--checkpoint", ckpt, "--tasks",
            "drawer-close-v3", "--episodes", "1", "--trials", "1"]  # fmt: skip
    out = trained / "refused.mcap"
    plain = cli(*base, "--suite", "metaworld-mt10", "-o", str(out))
    assert plain.returncode == 2, plain.stderr
    assert "reads the corner camera at 64 x 64; task drawer-close-v3 does not render it" in (
        one_line_error(plain)
    )
    assert not out.exists()
    noisy = cli(*base, "--suite", "metaworld-mt10-cameras", "--policy-arg", "geom_noise=0.01",
                "-o", str(out))  # fmt: skip
    assert noisy.returncode == 2 and "geom_noise does not apply" in one_line_error(noisy)
    assert not out.exists()
    # behind the policy service the refusal is each trial's error, and the run says so
    served = cli(*base, "--suite", "metaworld-mt10", "--policy-service", "-o", str(out))
    assert served.returncode == 3, served.stderr
    trials = read_run(out).trials
    assert list(trials["status"]) == ["error"]
    assert "does not render it" in trials["error"].iloc[0]
