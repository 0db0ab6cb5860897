"""The LeRobot runtime's recipe: LeRobot 0.4.4 with its policies, processors, dataset writer,
training and evaluation scripts, for `--policy lerobot:DIR` and `export --lerobot`.

LeRobot cannot share our environment: its policies import torchvision (the ResNet backbones of
diffusion and ACT), and PyPI's torchvision does not import beside the CPU build of torch that
our own learned policies use. So LeRobot lives in a runtime of its own, and it is a *policy*
runtime (LIBERO's is a simulator runtime): the policy service runs in this interpreter, the
simulator workers stay where their suite runs, and the run file records both sets of versions.

torch: LeRobot 0.4.4 declares ``torch<2.11`` and ``torchvision<0.26``; on this machine those
are CUDA builds from PyPI (several GB of downloads), while torch 2.14.1 and torchvision 0.29.1
lie on local disk, so LeRobot is installed without its declared dependencies and beside those
(its code runs on them: the tests train, save, load and evaluate a policy with it). Its other
dependencies are installed within LeRobot's own ranges, minus what only hardware, logging and
visualisation need (wandb, rerun, pynput, cmake, torchcodec: datasets decode with PyAV).
Meta-World 3.0.0 (LeRobot's ``metaworld`` extra) is installed for `lerobot-eval`'s own
Meta-World env, on MuJoCo 3.3.0 as our Meta-World suite.
"""

from __future__ import annotations

from evalharness.runtime.base import Runtime, RuntimeSpec

LEROBOT_VERSION = "0.4.4"


def environ(runtime: Runtime) -> dict[str, str]:
    """No Hub: every LeRobot cache inside the runtime, offline (a policy or dataset is a local
    directory; nothing is downloaded at run time)."""
    home = runtime.path / "hf-home"
    return {
        "HF_HOME": str(home),
        "HF_LEROBOT_HOME": str(home / "lerobot"),
        "HF_HUB_OFFLINE": "1",
        "HF_DATASETS_OFFLINE": "1",
        "TRANSFORMERS_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "TOKENIZERS_PARALLELISM": "false",
    }


RECIPE = RuntimeSpec(
    "lerobot",
    f"LeRobot {LEROBOT_VERSION} on torch 2.14.1 / torchvision 0.29.1",
    (
        # on local disk (see the module docstring)
        "torch==2.14.1",
        "torchvision==0.29.1",
        # LeRobot 0.4.4's own requirements and ranges (its METADATA)
        "datasets>=4.0.0,<5.0.0",
        "diffusers>=0.27.2,<0.36.0",
        "huggingface-hub>=0.34.2,<0.36.0",
        "accelerate>=1.10.0,<2.0.0",
        "setuptools>=71.0.0,<81.0.0",
        "einops>=0.8.0,<0.9.0",
        "opencv-python-headless>=4.9.0,<4.13.0",
        "av>=15.0.0,<16.0.0",
        "jsonlines>=4.0.0,<5.0.0",
        "packaging>=24.2,<26.0",
        "pyserial>=3.5,<4.0",
        "draccus==0.10.0",
        "gymnasium>=1.1.1,<2.0.0",
        "deepdiff>=7.0.1,<9.0.0",
        "imageio[ffmpeg]>=2.34.0,<3.0.0",
        "termcolor>=2.4.0,<4.0.0",
        # LeRobot's `metaworld` extra, for lerobot-eval's Meta-World env; MuJoCo as our suite's
        "metaworld==3.0.0",
        "mujoco==3.3.0",
        # what `evalharness serve` needs in this interpreter (the policy service)
        "click>=8.1",
        "msgpack>=1.0",
        "websockets>=15",
        "tqdm>=4.66",
    ),
    (f"lerobot=={LEROBOT_VERSION}",),
    "7 GB",
    fetches="torch 2.14.1 and torchvision 0.29.1 (~5.5 GB) from this machine's disk, LeRobot"
    " and its dependencies (~300 MB) from the package index; about 2 minutes here",
    versions=("lerobot", "torch", "torchvision", "metaworld", "mujoco", "diffusers", "datasets"),
    environ=environ,
)
