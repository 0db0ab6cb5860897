from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 600, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """Run `python -m evalharness ARGS` in a real subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "evalharness", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture(scope="session")
def tiny_checkpoints(tmp_path_factory):
    """Small reference policies trained for 2 epochs on reach-v3 (seconds, not minutes)."""
    from evalharness.policies.learned.train import TrainConfig, train

    out = tmp_path_factory.mktemp("ckpts")
    saved = {}
    for variant in ("early_fusion", "late_fusion", "baseline"):
        cfg = TrainConfig(
            variant=variant,
            tasks=("reach-v3",),
            out_dir=str(out),
            epochs=(1, 2),
            demos_per_task=3,
            demo_horizon=60,
            model={"d_model": 32, "layers": 1},
        )
        saved[variant] = train(cfg, log=lambda line: None)
    return out, saved
