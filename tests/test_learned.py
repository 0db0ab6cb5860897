"""Reference learned policies: fusion module, tokens, training, checkpoints, determinism."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from evalharness.policies.learned.model import GatedCrossAttention
from evalharness.policies.learned.plugin import EarlyFusion, LateFusion
from evalharness.policies.learned.tokens import CAMERA_POS, geometric_tokens, visual_tokens
from evalharness.policies.learned.train import TrainConfig, checkpoint_path, train
from evalharness.record.reader import read_run
from evalharness.rollout import make_context
from evalharness.scenarios import parse_scenario
from evalharness.suites import load_adapter


def test_fusion_keeps_shape_and_is_the_identity_with_the_gate_at_zero():
    with torch.random.fork_rng():
        torch.manual_seed(0)
        fusion = GatedCrossAttention(16, 4)
        x, g = torch.randn(3, 5, 16), torch.randn(3, 4, 16)
    assert fusion(x, g).shape == x.shape
    assert torch.equal(fusion(x, g), x)  # freshly initialised gate: exactly zero
    with torch.no_grad():
        fusion.gate.weight.normal_()
        fusion.gate.bias.fill_(0.5)
    assert not torch.equal(fusion(x, g), x)
    with torch.no_grad():
        fusion.gate.weight.zero_()
        fusion.gate.bias.zero_()
    assert torch.equal(fusion(x, g), x)


def test_visual_tokens_lack_depth_geometric_tokens_have_it():
    obs = np.zeros(39)
    obs[0:3] = [0.0, 0.6, 0.2]
    far = obs.copy()
    far[0:3] = CAMERA_POS + 1.5 * (obs[0:3] - CAMERA_POS)  # same camera ray, farther away
    assert np.allclose(visual_tokens(obs), visual_tokens(far))
    assert not np.allclose(geometric_tokens(obs)[0], geometric_tokens(far)[0])
    noisy, rmse = geometric_tokens(obs, 0.05, np.random.default_rng(1))
    again, rmse2 = geometric_tokens(obs, 0.05, np.random.default_rng(1))
    assert np.array_equal(noisy, again) and rmse == rmse2 and 0.02 < rmse < 0.1


@pytest.fixture(scope="module")
def checkpoints(tiny_checkpoints):
    return tiny_checkpoints


def test_checkpoint_layout_and_config(checkpoints):
    out, saved = checkpoints
    assert saved["early_fusion"] == [
        checkpoint_path(out, "early_fusion", 1),
        checkpoint_path(out, "early_fusion", 2),
    ]
    data = torch.load(saved["early_fusion"][-1], weights_only=False)
    assert data["epoch"] == 2 and data["config"]["variant"] == "early_fusion"
    assert list(data["training"]["tasks"]) == ["reach-v3"]
    # same arguments, same weights: training is seeded, and its thread count is its own (a
    # policy built in this process before, as the image policy's test does, sets 1 thread)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    again = train(
        TrainConfig(
            variant="early_fusion",
            tasks=("reach-v3",),
            out_dir=str(out / "again"),
            epochs=(1,),
            demos_per_task=3,
            demo_horizon=60,
            model={"d_model": 32, "layers": 1},
        ),
        log=lambda line: None,
    )
    assert torch.get_num_threads() == 1  # restored
    torch.set_num_threads(threads)
    first = torch.load(saved["early_fusion"][0], weights_only=False)["state_dict"]
    second = torch.load(again[0], weights_only=False)["state_dict"]
    assert all(torch.equal(first[k], second[k]) for k in first)


def _actions(policy_cls, ckpt, trial, geom_noise=0.0):
    env = load_adapter("metaworld").make_env(trial.key.task, {})
    policy = policy_cls(str(ckpt), geom_noise=geom_noise)
    obs = env.reset(trial)
    policy.reset(make_context(trial, env, "metaworld"))
    out = [policy.act(obs) for _ in range(3)]
    return np.stack(out), policy.trial_metrics()


def test_same_trial_same_actions_other_noise_other_actions(checkpoints):
    _, saved = checkpoints
    trials = parse_scenario(
        'name = "t"\nadapter = "metaworld"\nseed = 5\nepisodes = 1\n'
        'trials = 2\nhorizon = 20\n[[tasks]]\nname = "reach-v3"\n'
    ).trials()
    for cls, variant in ((EarlyFusion, "early_fusion"), (LateFusion, "late_fusion")):
        a1, m1 = _actions(cls, saved[variant][-1], trials[0], geom_noise=0.02)
        a2, m2 = _actions(cls, saved[variant][-1], trials[0], geom_noise=0.02)
        b, _ = _actions(cls, saved[variant][-1], trials[1], geom_noise=0.02)
        assert np.array_equal(a1, a2) and m1 == m2
        assert not np.allclose(a1, b)
        assert m1["geom_noise_std"] == 0.02 and 0.005 < m1["geom_rmse"] < 0.05


def test_outcomes_identical_across_worker_counts(checkpoints, tmp_path, cli):
    _, saved = checkpoints
    results = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}.mcap"
        proc = cli(
            "run",
            "--policy",
            "plugin:early_fusion",
            "--checkpoint",
            str(saved["early_fusion"][-1]),
            "--policy-arg",
            "geom_noise=0.01",
            "--suite",
            "metaworld-mt10",
            "--tasks",
            "reach-v3",
            "--episodes",
            "2",
            "--trials",
            "2",
            "--workers",
            str(workers),
            "--out",
            str(out),
            "--quiet",
        )
        assert proc.returncode == 0, proc.stderr
        frame = read_run(out).trials
        results.append(frame[["key", "success", "steps", "metric.geom_rmse"]].to_dict("records"))
        assert (frame["status"] == "ok").all()
    assert results[0] == results[1]
    assert read_run(out).info["policy"]["checkpoint_digest"].startswith("sha256:")


def test_missing_checkpoint_and_wrong_variant(checkpoints, cli, tmp_path):
    _, saved = checkpoints
    proc = cli(
        "run",
        "--policy",
        "plugin:early_fusion",
        "--suite",
        "smoke",
        "--out",
        str(tmp_path / "x.mcap"),
    )
    assert proc.returncode == 2 and "needs --checkpoint" in proc.stderr
    proc = cli(
        "run",
        "--policy",
        "plugin:early_fusion",
        "--checkpoint",
        str(saved["baseline"][-1]),
        "--suite",
        "smoke",
        "--out",
        str(tmp_path / "y.mcap"),
    )
    assert proc.returncode == 2 and "holds a 'baseline' model" in proc.stderr


def test_without_torch_the_plugins_are_unavailable_with_the_hint(tmp_path):
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'torch':\n"
        "            raise ImportError('blocked')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import importlib.util\n"
        "importlib.util.find_spec = (lambda f: (lambda name, *a: None if name == 'torch' else f(name, *a)))(importlib.util.find_spec)\n"
        "from evalharness.cli import main\n"
        "main()\n"
    )
    listing = subprocess.run(
        [sys.executable, "-c", code, "policies"], capture_output=True, text=True
    )
    assert listing.returncode == 0, listing.stderr
    line = next(li for li in listing.stdout.splitlines() if li.startswith("plugin:early_fusion"))
    assert "unavailable" in line and "evalharness[learned]" in line
    run = subprocess.run(
        [
            sys.executable,
            "-c",
            code,
            "run",
            "--policy",
            "plugin:early_fusion",
            "--suite",
            "smoke",
            "--out",
            str(tmp_path / "z.mcap"),
        ],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2 and "evalharness[learned]" in run.stderr
