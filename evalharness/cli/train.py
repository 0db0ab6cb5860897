"""`evalharness-train` (also `evalharness train`): train a reference policy."""

from __future__ import annotations

import click

from evalharness.cli import exit_codes
from evalharness.cli.options import AliasedOption, split_ints, split_tasks
from evalharness.suites.metaworld import CAMERAS


@click.command(epilog=exit_codes(0, 2, 130, meaning={130: "interrupted (Ctrl-C / SIGTERM)"}))
@click.option(
    "--policy",
    "variant",
    required=True,
    type=click.Choice(["baseline", "early_fusion", "late_fusion", "image_flow"]),
    help="The reference policy to train (image_flow learns from a camera image).",
)
@click.option("--tasks", required=True, metavar="A,B", help="Meta-World tasks to learn.")
@click.option(
    "--out-dir",
    "--out",
    "out_dir",
    cls=AliasedOption,
    hidden_aliases=("--out",),
    default="ckpts",
    show_default=True,
    type=click.Path(file_okay=False),
    help="Checkpoints go to OUT_DIR/<policy>/epoch_<N>.pt",
)
@click.option(
    "--epochs",
    default="1,5,10,15,18,20,25,30,40,50,60,70,80,90,100",
    show_default=True,
    help="Epochs at which to save a checkpoint.",
)
@click.option(
    "--demos",
    type=click.IntRange(min=1),
    default=30,
    show_default=True,
    help="Expert demonstrations per task.",
)
@click.option(
    "--camera",
    type=click.Choice(CAMERAS),
    default="corner",
    show_default=True,
    help="image_flow: the Meta-World camera it learns from (the suite must render it).",
)
@click.option(
    "--camera-size",
    type=click.IntRange(16, 512),
    default=64,
    show_default=True,
    help="image_flow: the camera's side in pixels (as the suite's camera_size).",
)
@click.option(
    "--seed",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Seeds the demonstrations' scenes and noise, the initialisation and the batch order.",
)
@click.option("--force", is_flag=True, help="Replace an earlier training in OUT_DIR/<policy>.")
def train(
    variant: str,
    tasks: str,
    out_dir: str,
    epochs: str,
    demos: int,
    camera: str,
    camera_size: int,
    seed: int,
    force: bool,
) -> None:
    """Train a reference flow-matching policy on scripted-expert demonstrations (CPU) and save
    checkpoints at the listed epochs. The same arguments give the same checkpoints. The
    --camera options apply to image_flow only."""
    from evalharness.errors import EvalHarnessError
    from evalharness.policies.learned import torch_missing

    reason = torch_missing()
    if reason:
        raise EvalHarnessError(f"evalharness-train {reason}")
    from evalharness.policies.learned.train import TrainConfig
    from evalharness.policies.learned.train import train as run_training

    cfg = TrainConfig(
        variant=variant,
        tasks=tuple(split_tasks(tasks, required=True) or ()),
        out_dir=out_dir,
        epochs=tuple(split_ints(epochs, "--epochs")),
        demos_per_task=demos,
        camera=camera,
        camera_size=camera_size,
        seed=seed,
        force=force,
    )
    run_training(cfg, log=lambda line: click.echo(line, err=True))


def main() -> None:
    import sys

    from evalharness.cli import run_guarded

    sys.exit(run_guarded(train, sys.argv[1:], "evalharness-train"))
