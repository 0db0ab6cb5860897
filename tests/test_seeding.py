import hashlib
import subprocess
import sys

import numpy as np

from evalharness import seeding


def _reference_seed(master, key):
    """The documented recipe, written out independently of evalharness.seeding."""
    state = np.random.SeedSequence(master, spawn_key=key).generate_state(1, np.uint64)
    return int(state[0]) >> 1


def _h(task):
    return int.from_bytes(hashlib.sha256(task.encode()).digest()[:8], "little")


def test_seeds_follow_the_documented_derivation():
    assert seeding.scene_seed(42, "pick-place-v3", 3) == _reference_seed(
        42, (0, _h("pick-place-v3"), 3)
    )
    assert seeding.noise_seed(42, "pick-place-v3", 3, 7) == _reference_seed(
        42, (1, _h("pick-place-v3"), 3, 7, 0)
    )
    assert seeding.noise_seed(42, "reach-v3", 0, 0, repeat=4) == _reference_seed(
        42, (1, _h("reach-v3"), 0, 0, 4)
    )


def test_scene_shared_within_episode_noise_per_trial():
    a = seeding.trial_seeds(42, "push-v3", 1, 0)
    b = seeding.trial_seeds(42, "push-v3", 1, 1)
    c = seeding.trial_seeds(42, "push-v3", 2, 0)
    assert a.scene == b.scene != c.scene
    assert len({a.noise, b.noise, c.noise}) == 3
    assert seeding.trial_seeds(43, "push-v3", 1, 0) != a
    assert seeding.trial_seeds(42, "push-v3", 1, 0, repeat=1).scene == a.scene
    assert seeding.trial_seeds(42, "push-v3", 1, 0, repeat=1).noise != a.noise


def test_seeds_fit_signed_64_bit():
    seeds = [seeding.noise_seed(s, "t", e, t) for s in range(5) for e in range(5) for t in range(5)]
    assert all(0 <= s < 2**63 for s in seeds)
    assert len(set(seeds)) == len(seeds)


def test_seeds_identical_in_another_process():
    """Task hashing must not depend on the process (Python's hash() is salted)."""
    code = (
        "from evalharness import seeding; "
        "print(seeding.scene_seed(5, 'door-open-v3', 2), seeding.noise_seed(5, 'door-open-v3', 2, 1))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={"PYTHONHASHSEED": "123"},
        check=True,
    ).stdout.split()
    assert [int(x) for x in out] == [
        seeding.scene_seed(5, "door-open-v3", 2),
        seeding.noise_seed(5, "door-open-v3", 2, 1),
    ]
