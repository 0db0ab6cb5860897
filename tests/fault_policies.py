"""Policies that misbehave on purpose, loaded by file path (`tests/fault_policies.py:Name`).

Each wraps the oracle so that every other trial succeeds normally; the fault strikes only the
trial named by (task, episode, trial)."""

from __future__ import annotations

import os
import signal
import time

from evalharness.policies.oracle import OraclePolicy


class _Faulty(OraclePolicy):
    takes_checkpoint = True  # studies pass checkpoint files it does not read

    def __init__(self, checkpoint=None, task="reach-v3", episode=0, trial=1, noise_std=0.5):
        super().__init__(checkpoint, noise_std=noise_std)
        self.target = (task, episode, trial)

    def reset(self, ctx):
        super().reset(ctx)
        self.hit = (ctx.task, ctx.episode, ctx.trial) == self.target


class Segfault(_Faulty):
    """Kills its own worker process with SIGSEGV at the start of the target trial."""

    def act(self, obs):
        if self.hit:
            os.kill(os.getpid(), signal.SIGSEGV)
        return super().act(obs)


class Hang(_Faulty):
    """Never returns from act() in the target trial."""

    def act(self, obs):
        while self.hit:
            time.sleep(1)
        return super().act(obs)


class Raise(_Faulty):
    """Raises in act(); with task="*" in every trial."""

    def act(self, obs):
        if self.hit or self.target[0] == "*":
            raise RuntimeError("policy exploded on purpose")
        return super().act(obs)


class Slow(OraclePolicy):
    """The oracle, slowed down so that a test can interrupt a run part-way."""

    takes_checkpoint = True  # studies pass checkpoint files it does not read

    def __init__(self, checkpoint=None, delay=0.01, noise_std=0.5):
        super().__init__(checkpoint, noise_std=noise_std)
        self.delay = delay

    def act(self, obs):
        time.sleep(self.delay)
        return super().act(obs)


class Flaky(_Faulty):
    """Raises in act() of the target trial while the file named by $EVALHARNESS_TEST_FAULT
    exists: a fault that goes away without any change to the policy's code or arguments (an
    infrastructure failure, say)."""

    def act(self, obs):
        flag = os.environ.get("EVALHARNESS_TEST_FAULT")
        if self.hit and flag and os.path.exists(flag):
            raise RuntimeError("flaky infrastructure failed on purpose")
        return super().act(obs)


class Counting(OraclePolicy):
    """The oracle, appending a line to the file named by $EVALHARNESS_TEST_COUNT each time it
    is constructed (in whichever process builds it)."""

    takes_checkpoint = True  # studies pass checkpoint files it does not read

    def __init__(self, checkpoint=None, noise_std=0.5):
        super().__init__(checkpoint, noise_std=noise_std)
        with open(os.environ["EVALHARNESS_TEST_COUNT"], "a") as fh:
            fh.write(f"{os.getpid()}\n")


class CountingPlain(Counting):
    """Counting, served one trial per instance (its own `act` turns act_batch off)."""

    def act(self, obs):
        return super().act(obs)
