"""The only place where seeds are derived.

Every seed a trial uses is a pure function of the master seed and the trial's key
(task, episode, trial), plus a `repeat` index for variance studies. Nothing here depends on
execution order, worker id, process, or how many trials ran before.

Derivation (documented, stable across releases; changing it changes every run file's seeds):

* a task name is hashed with SHA-256 (first 8 bytes, little endian): Python's ``hash`` is
  salted per process and must never be used;
* ``scene_seed = SeedSequence(master, spawn_key=(SCENE, task_hash, episode))``: the scene of
  an episode (object and goal placement, layout) is shared by all of its trials;
* ``noise_seed = SeedSequence(master, spawn_key=(NOISE, task_hash, episode, trial, repeat))``:
  the policy's noise stream (initial diffusion / flow-matching noise, sampling, action noise).
  ``repeat`` is 0 for ordinary runs; a variance study sets it to the repeat index, which varies
  the noise while keeping the scenes;
* each seed is the first 64-bit word of the sequence's state, shifted right by one so that it
  fits a signed 64-bit integer (pandas, JSON, SQL).

The stream ids SCENE and NOISE keep the two streams independent even when the tuples coincide.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

SCENE = 0
NOISE = 1


def task_hash(task: str) -> int:
    """A stable 64-bit integer for a task name (SHA-256; not Python's salted ``hash``)."""
    return int.from_bytes(hashlib.sha256(task.encode("utf-8")).digest()[:8], "little")


def _seed(master_seed: int, spawn_key: tuple[int, ...]) -> int:
    seq = np.random.SeedSequence(entropy=master_seed, spawn_key=spawn_key)
    return int(seq.generate_state(1, dtype=np.uint64)[0]) >> 1


def scene_seed(master_seed: int, task: str, episode: int) -> int:
    """Seed of the scene of (task, episode): identical for every trial of that episode."""
    return _seed(master_seed, (SCENE, task_hash(task), episode))


def noise_seed(master_seed: int, task: str, episode: int, trial: int, repeat: int = 0) -> int:
    """Seed of the policy's noise stream of one trial (and one repeat of it)."""
    return _seed(master_seed, (NOISE, task_hash(task), episode, trial, repeat))


@dataclass(frozen=True, slots=True)
class TrialSeeds:
    scene: int
    noise: int


def trial_seeds(
    master_seed: int, task: str, episode: int, trial: int, repeat: int = 0
) -> TrialSeeds:
    """Both seeds of one trial."""
    return TrialSeeds(
        scene=scene_seed(master_seed, task, episode),
        noise=noise_seed(master_seed, task, episode, trial, repeat),
    )


def generator(seed: int) -> np.random.Generator:
    """The generator every consumer of a derived seed uses (PCG64)."""
    return np.random.Generator(np.random.PCG64(seed))


ORDER = 2  # spawn-key namespace of the sequential run order (scenes 0, noise 1)


def trial_order(master_seed: int, n_trials: int) -> list[int]:
    """The order in which a sequential run (`run --sequential-against`) executes and monitors
    its n planned trials: a permutation drawn from the master seed alone, never from outcomes.
    A random order makes the arriving discordant pairs exchangeable across the fixed scenes,
    which the anytime-valid e-process needs (fed scene by scene it is not valid)."""
    rng = np.random.Generator(np.random.PCG64(_seed(master_seed, (ORDER,))))
    return [int(i) for i in rng.permutation(n_trials)]
