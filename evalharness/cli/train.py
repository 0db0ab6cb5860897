"""`evalharness-train` (also `evalharness train`): train a reference policy."""

from __future__ import annotations

import click

from evalharness.cli import EXIT_CODES


@click.command(epilog=EXIT_CODES)
@click.option(
    "--policy",
    "variant",
    required=True,
    type=click.Choice(["baseline", "early_fusion", "late_fusion"]),
)
@click.option("--tasks", required=True, metavar="A,B", help="Meta-World tasks to learn.")
@click.option(
    "--out",
    "out_dir",
    default="ckpts",
    show_default=True,
    help="Checkpoints go to OUT/<policy>/epoch_<N>.pt",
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
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
def train(variant: str, tasks: str, out_dir: str, epochs: str, demos: int, seed: int) -> None:
    """Train a reference flow-matching policy on scripted-expert demonstrations (CPU) and save
    checkpoints at the listed epochs."""
    from evalharness.errors import EvalHarnessError
    from evalharness.policies.learned import torch_missing

    reason = torch_missing()
    if reason:
        raise EvalHarnessError(f"evalharness-train {reason}")
    from evalharness.policies.learned.train import TrainConfig
    from evalharness.policies.learned.train import train as run_training

    try:
        epoch_list = tuple(int(e) for e in epochs.split(",") if e.strip())
    except ValueError:
        raise EvalHarnessError(
            f"--epochs must be a comma-separated list of integers: {epochs!r}"
        ) from None
    task_list = tuple(t.strip() for t in tasks.split(",") if t.strip())
    cfg = TrainConfig(
        variant=variant,
        tasks=task_list,
        out_dir=out_dir,
        epochs=epoch_list,
        demos_per_task=demos,
        seed=seed,
    )
    run_training(cfg, log=lambda line: click.echo(line, err=True))


def main() -> None:
    import sys

    from evalharness.cli import cli

    cli.main(["train", *sys.argv[1:]], prog_name="evalharness-train")
