"""Training the reference policies from scripted-expert demonstrations (CPU, minutes).

Demonstrations: Meta-World's scripted experts on training scenes drawn from a training master
seed (never the evaluation seed), executed with Gaussian action noise for state coverage and
labelled with the expert's clean actions (DART-style). Samples are (visual tokens, geometric
tokens, task id, the next H clean actions); for the image policy (``image_flow``), (the camera
frame as the evaluation suite renders it, the hand's position and gripper opening, task id, the
next H clean actions). Loss: flow matching (model.FlowMatching.flow_loss).
Everything is seeded: the same arguments give the same checkpoints.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.scenarios import parse_scenario
from evalharness.seeding import generator

DEFAULT_EPOCHS = (1, 5, 10, 15, 18, 20, 25, 30, 40, 50, 60, 70, 80, 90, 100)


@dataclass(frozen=True)
class TrainConfig:
    variant: str
    tasks: tuple[str, ...]
    out_dir: str = "ckpts"
    epochs: tuple[int, ...] = DEFAULT_EPOCHS
    demos_per_task: int = 30
    demo_noise: float = 0.3
    demo_horizon: int = 200
    seed: int = 0
    batch_size: int = 256
    lr: float = 1e-3
    model: dict[str, Any] = field(default_factory=dict)  # ModelConfig overrides
    camera: str = "corner"  # image_flow: the Meta-World camera it learns from ...
    camera_size: int = 64  # ... at this resolution (metaworld-mt10-cameras renders corner at 64)
    force: bool = False  # replace the checkpoints of an earlier training in out_dir/variant


def checkpoint_path(out_dir: str | Path, variant: str, epoch: int) -> Path:
    """The documented layout: <out_dir>/<variant>/epoch_<N>.pt"""
    return Path(out_dir) / variant / f"epoch_{epoch}.pt"


def check_tasks(tasks: Sequence[str]) -> None:
    """Refuse tasks Meta-World does not have, with a did-you-mean hint."""
    from evalharness.errors import did_you_mean

    try:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    except ModuleNotFoundError:
        raise EvalHarnessError(
            "training needs Meta-World: pip install 'evalharness[metaworld]'"
        ) from None
    for task in tasks:
        if task not in ALL_V3_ENVIRONMENTS:
            raise EvalHarnessError(
                f"unknown Meta-World task {task!r}{did_you_mean(task, ALL_V3_ENVIRONMENTS)}"
            )


def claim_output(out_dir: str | Path, variant: str, force: bool) -> None:
    """Refuse to train into a directory that holds an earlier training (its epochs would mix
    with the new ones), unless `force`: then the earlier checkpoints are removed first."""
    directory = Path(out_dir) / variant
    earlier = sorted(directory.glob("epoch_*.pt")) + sorted(directory.glob("training.json"))
    if earlier and not force:
        raise EvalHarnessError(
            f"{directory} already holds a training ({len(earlier)} files); pass --force to"
            " replace it, or choose another --out-dir"
        )
    for path in earlier:
        path.unlink()


def collect_demos(
    tasks: Sequence[str],
    n: int,
    noise: float,
    seed: int,
    horizon: int,
    chunk: int,
    camera: tuple[str, int] | None = None,
) -> dict[str, np.ndarray]:
    """Expert demonstrations as arrays: visual (N,4,7), geometric (N,4,8), task (N,),
    actions (N,chunk,4); with ``camera`` (name, size) instead of the tokens: image (N,S,S,3)
    uint8 rendered by the suite adapter exactly as in evaluation, and proprio (N,4)."""
    from metaworld.policies import ENV_POLICY_MAP

    from evalharness.policies.learned.model import PROPRIO_DIM
    from evalharness.policies.learned.tokens import geometric_tokens, visual_tokens
    from evalharness.policies.oracle import quiet_metaworld_warnings
    from evalharness.suites.metaworld import MetaWorldTaskEnv

    quiet_metaworld_warnings()
    text = (
        f'name = "train"\nadapter = "metaworld"\nseed = {seed}\nepisodes = {n}\ntrials = 1\n'
        f"horizon = {horizon}\n" + "".join(f'[[tasks]]\nname = "{t}"\n' for t in tasks)
    )
    options: dict[str, Any] = {}
    if camera is not None:
        options = {"camera_obs": True, "cameras": [camera[0]], "camera_size": camera[1]}
    visual, geometric, task_ids, actions, images = [], [], [], [], []
    for trial in parse_scenario(text).trials():
        env = MetaWorldTaskEnv(trial.key.task, options)
        expert = ENV_POLICY_MAP[trial.key.task]()  # type: ignore[abstract]
        rng = generator(trial.seeds.noise)
        obs = env.reset(trial)
        states, labels = [], []
        for _ in range(horizon):
            if camera is not None:
                images.append(obs[f"{camera[0]}_image"])
                obs = obs["state"]
            clean = np.clip(expert.get_action(obs), -1, 1)
            states.append(obs)
            labels.append(clean)
            result = env.step(np.clip(clean + rng.normal(0, noise, 4), -1, 1))
            obs = result.obs
            if result.success:
                break
        env.close()
        labels_arr = np.asarray(labels)
        for t, state in enumerate(states):
            idx = np.minimum(np.arange(t, t + chunk), len(labels_arr) - 1)
            if camera is None:
                visual.append(visual_tokens(state))
                geometric.append(geometric_tokens(state)[0])
            else:
                visual.append(np.asarray(state[:PROPRIO_DIM]))
            task_ids.append(tasks.index(trial.key.task))
            actions.append(labels_arr[idx])
    if camera is not None:
        return {
            "image": np.asarray(images, np.uint8),
            "proprio": np.asarray(visual, np.float32),
            "task": np.asarray(task_ids, np.int64),
            "actions": np.asarray(actions, np.float32),
        }
    return {
        "visual": np.asarray(visual, np.float32),
        "geometric": np.asarray(geometric, np.float32),
        "task": np.asarray(task_ids, np.int64),
        "actions": np.asarray(actions, np.float32),
    }


def train(cfg: TrainConfig, log: Callable[[str], None] = print) -> list[Path]:
    """Train one variant and save checkpoints at cfg.epochs; returns their paths."""
    import torch

    from evalharness.policies.learned.model import (
        IMAGE_VARIANTS,
        VARIANTS,
        ModelConfig,
        build_net,
        image_input,
    )

    if cfg.variant not in VARIANTS:
        raise EvalHarnessError(f"unknown policy {cfg.variant!r}; choose from {', '.join(VARIANTS)}")
    if not cfg.tasks:
        raise EvalHarnessError("no training tasks given")
    epochs = sorted(set(cfg.epochs))
    if not epochs or epochs[0] < 1:
        raise EvalHarnessError(f"epochs must be positive integers, got {cfg.epochs}")
    images = cfg.variant in IMAGE_VARIANTS
    if images:
        from evalharness.suites.metaworld import check_option_values

        os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering, before mujoco loads
        camera = {"camera_obs": True, "cameras": [cfg.camera], "camera_size": cfg.camera_size}
        check_option_values(camera)
    check_tasks(cfg.tasks)
    claim_output(cfg.out_dir, cfg.variant, cfg.force)
    extra: dict[str, Any] = {"camera": cfg.camera, "image_size": cfg.camera_size} if images else {}
    model_cfg = ModelConfig(variant=cfg.variant, tasks=tuple(cfg.tasks), **extra, **cfg.model)
    start = time.perf_counter()
    data = collect_demos(
        cfg.tasks,
        cfg.demos_per_task,
        cfg.demo_noise,
        cfg.seed + 1000,
        cfg.demo_horizon,
        model_cfg.chunk,
        (cfg.camera, cfg.camera_size) if images else None,
    )
    n = len(data["task"])
    log(
        f"collected {n} samples from {cfg.demos_per_task} demos x {len(cfg.tasks)} tasks"
        f" in {time.perf_counter() - start:.1f} s"
    )
    # a fixed thread count, whatever this process set before (a policy built in-process sets
    # 1): a kernel's reduction order, hence the weights' last bits, depends on it
    previous = torch.get_num_threads()
    torch.set_num_threads(training_threads())
    with torch.random.fork_rng(devices=[]):  # seeded init without touching the global RNG
        torch.manual_seed(cfg.seed)
        net = build_net(model_cfg)
    gen = torch.Generator().manual_seed(cfg.seed)
    order_rng = np.random.Generator(np.random.PCG64(cfg.seed))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-4)
    tensors = {k: torch.as_tensor(v) for k, v in data.items()}
    saved = []
    for epoch in range(1, epochs[-1] + 1):
        net.train()
        total = 0.0
        for batch in np.array_split(order_rng.permutation(n), max(1, n // cfg.batch_size)):
            idx = torch.as_tensor(batch)
            acts = tensors["actions"][idx]
            eps = torch.randn(acts.shape, generator=gen)
            k = torch.rand(len(idx), generator=gen)
            inputs: tuple[torch.Tensor, torch.Tensor | None]
            if images:
                inputs = (image_input(tensors["image"][idx]), tensors["proprio"][idx])
            else:
                geo = tensors["geometric"][idx] if cfg.variant != "baseline" else None
                inputs = (tensors["visual"][idx], geo)
            loss = net.loss((*inputs, tensors["task"][idx]), acts, eps, k)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        if epoch in epochs:
            path = checkpoint_path(cfg.out_dir, cfg.variant, epoch)
            path.parent.mkdir(parents=True, exist_ok=True)
            torch.save(
                {
                    "config": model_cfg.to_dict(),
                    "state_dict": net.state_dict(),
                    "epoch": epoch,
                    "training": asdict(cfg),
                    "loss": total / n,
                    "samples": n,
                },
                path,
            )
            saved.append(path)
            log(
                f"epoch {epoch:3d}  loss {total / n:.4f}  -> {path}"
                f"  ({time.perf_counter() - start:.0f} s)"
            )
    (Path(cfg.out_dir) / cfg.variant / "training.json").write_text(
        json.dumps(asdict(cfg), indent=2, default=list)
    )
    torch.set_num_threads(previous)
    return saved


def training_threads() -> int:
    """The CPU threads training uses: every core this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)
