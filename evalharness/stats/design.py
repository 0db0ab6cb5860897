"""Planning a design with scenes: power of the exact tests the harness runs, by simulation.

The model (what `evalharness plan --scenes` assumes, all of it stated):
* Scene k has success rates pA_k, pB_k. pA_k ~ Beta with mean pA and intra-class correlation
  `dispersion` (phi: the share of a trial's variance that is between scenes; 0 = identical
  scenes); pB_k = clip(pA_k + shift + e_k), e_k ~ N(0, effect_sd) (the gap varies across
  scenes by effect_sd). The clip at 0 and 1 would shrink the mean gap near the ends (0.85 ->
  0.90 with dispersion 0.3 and effect sd 0.1 simulates +0.016 with shift = pB - pA), so the
  shift is solved for: E[pB_k] = pB, and the printed rates are the simulated ones.
* Within a scene, a trial's two outcomes share a uniform draw with probability rho (common
  random numbers make them agree more) and are independent otherwise. The discordance is
  linear in rho for given scene rates, P(A != B) = rho |pA_k - pB_k| + (1 - rho) (pA_k (1 -
  pB_k) + pB_k (1 - pA_k)), so rho is solved over the scene distribution: the simulated
  discordance is `discordance` (default: independent trials), not the one at the mean rates.
  Both are solved on a fixed calibration sample of 200,000 scenes (seeded, so a plan is
  reproducible), to about 0.001.
* The tests are the harness's own: "scenes" the pooled McNemar (auto rule, two-sided), and
  "population" the cluster sign-flip over scenes (the simulation enumerates the flips up to 16
  scenes and draws random flips above; the harness's own test is exact for every K).

`power` returns the rejection rate over `sims` seeded simulated studies (with its Monte Carlo
standard error); `search` tries (scenes, trials per scene) designs within a rollout budget.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import stats

from evalharness.stats.mcnemar import DEFAULT_THRESHOLD


@dataclass(frozen=True)
class Effect:
    """What is planned for: mean rates of A (baseline) and B, scene dispersion, the spread of
    the gap across scenes, and the discordance of a pair (None: independent trials)."""

    rate_a: float
    rate_b: float
    dispersion: float = 0.0
    effect_sd: float = 0.0
    discordance: float | None = None

    def __post_init__(self) -> None:
        for name in ("rate_a", "rate_b"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"{name} must be in (0, 1), got {getattr(self, name)}")
        if not 0 <= self.dispersion < 1:
            raise ValueError(f"dispersion must be in [0, 1), got {self.dispersion}")
        if self.effect_sd < 0:
            raise ValueError(f"effect_sd must be >= 0, got {self.effect_sd}")
        lo, hi = self.discordance_range
        if self.discordance is not None and not lo - 1e-12 <= self.discordance <= hi + 1e-12:
            raise ValueError(
                f"discordance must lie in [{lo:.4f}, {hi:.4f}] for rates {self.rate_a},"
                f" {self.rate_b} (from agreeing as much as possible to independent trials)"
            )

    @property
    def discordance_range(self) -> tuple[float, float]:
        """The discordance of the scene model from agreeing as much as possible (rho = 1:
        E |pA_k - pB_k|) to independent trials (rho = 0)."""
        return _calibration(self.rate_a, self.rate_b, self.dispersion, self.effect_sd)[1:]

    @property
    def shift(self) -> float:
        """The shift of pB_k over pA_k that makes E[pB_k] = rate_b despite the clip."""
        return _calibration(self.rate_a, self.rate_b, self.dispersion, self.effect_sd)[0]

    @property
    def rho(self) -> float:
        """The probability that a pair shares its uniform draw (see the module doc)."""
        low, independent = self.discordance_range
        if self.discordance is None or independent - low < 1e-12:
            return 0.0
        return float(np.clip((independent - self.discordance) / (independent - low), 0, 1))


CALIBRATION_SCENES = 200_000


@functools.lru_cache(maxsize=256)
def _calibration(
    rate_a: float, rate_b: float, dispersion: float, effect_sd: float
) -> tuple[float, float, float]:
    """(shift, E |pA_k - pB_k|, E[pA_k (1 - pB_k) + pB_k (1 - pA_k)]) of the scene model, on a
    fixed sample of scenes (quantiles of pA's Beta, seeded normal gaps)."""
    from scipy.optimize import brentq

    rng = np.random.Generator(np.random.PCG64(20261222))
    u = (np.arange(CALIBRATION_SCENES) + 0.5) / CALIBRATION_SCENES
    if dispersion > 0:
        conc = 1 / dispersion - 1
        pa = stats.beta.ppf(u, rate_a * conc, (1 - rate_a) * conc)
        pa = pa[rng.permutation(CALIBRATION_SCENES)]
    else:
        pa = np.full(CALIBRATION_SCENES, rate_a)
    e = rng.normal(0, effect_sd, size=CALIBRATION_SCENES) if effect_sd > 0 else 0.0

    def mean_b(shift: float) -> float:
        return float(np.mean(np.clip(pa + shift + e, 0, 1)))

    gap = rate_b - rate_a
    if dispersion == 0 and effect_sd == 0:
        shift = gap  # nothing is clipped
    else:
        shift = float(brentq(lambda x: mean_b(x) - rate_b, -2.0, 2.0, xtol=1e-10))
    pb = np.clip(pa + shift + e, 0, 1)
    together = float(np.mean(np.abs(pa - pb)))
    independent = float(np.mean(pa * (1 - pb) + pb * (1 - pa)))
    return shift, together, independent


@dataclass(frozen=True)
class DesignPower:
    scenes: int
    trials_per_scene: int
    inference: str
    power: float
    mc_se: float
    sims: int
    simulated_rate_a: float = float("nan")  # what the simulated studies had: mean rates ...
    simulated_rate_b: float = float("nan")
    simulated_discordance: float = float("nan")  # ... and P(the pair disagrees)

    @property
    def rollouts(self) -> int:
        return self.scenes * self.trials_per_scene

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "rollouts": self.rollouts}


def _scene_rates(effect: Effect, k: int, rng: np.random.Generator) -> tuple[Any, Any]:
    if effect.dispersion > 0:
        conc = 1 / effect.dispersion - 1
        pa = rng.beta(effect.rate_a * conc, (1 - effect.rate_a) * conc, size=k)
    else:
        pa = np.full(k, effect.rate_a)
    gap = effect.shift + rng.normal(0, effect.effect_sd, size=k)
    return pa, np.clip(pa + gap, 0, 1)


def simulate_counts(
    effect: Effect, scenes: int, trials: int, sims: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Per-scene discordant counts b_k (only A succeeds), c_k (only B), shape (sims, scenes),
    and the total successes of A and of B over every simulated trial."""
    b = np.empty((sims, scenes), dtype=np.int64)
    c = np.empty((sims, scenes), dtype=np.int64)
    wins_a = wins_b = 0
    rho = effect.rho
    for s in range(sims):
        pa, pb = _scene_rates(effect, scenes, rng)
        shared = rng.random((scenes, trials)) < rho
        u = rng.random((scenes, trials))
        v = np.where(shared, u, rng.random((scenes, trials)))
        ya, yb = u < pa[:, None], v < pb[:, None]
        b[s], c[s] = (ya & ~yb).sum(1), (~ya & yb).sum(1)
        wins_a, wins_b = wins_a + int(ya.sum()), wins_b + int(yb.sum())
    return b, c, (wins_a, wins_b)


def _mcnemar_p(b: np.ndarray, c: np.ndarray, threshold: int) -> np.ndarray:
    n = b + c
    low = np.minimum(b, c)
    exact = np.minimum(1.0, 2 * stats.binom.cdf(low, n, 0.5))
    x2 = np.maximum(np.abs(b - c) - 1, 0) ** 2 / np.maximum(n, 1)
    yates = stats.chi2.sf(x2, 1)
    return np.where(n == 0, 1.0, np.where(n < threshold, exact, yates))


def _sign_flip_p(d: np.ndarray, rng: np.random.Generator, resamples: int) -> np.ndarray:
    """Two-sided sign-flip p for each row of d (sims, K): exact enumeration up to 16 clusters,
    as `clustered.sign_flip`; above, random flips, p = (hits + 1)/(R + 1) (`clustered.sign_flip`
    itself stays exact for every K)."""
    k = d.shape[1]
    observed = np.abs(d.sum(1))
    if k <= 16:
        signs = 1 - 2 * ((np.arange(2**k)[:, None] >> np.arange(k)) & 1)
        sums = np.abs(d @ signs.T)
        p = np.mean(sums >= observed[:, None] - 1e-9, axis=1)
    else:
        signs = rng.choice(np.array([-1.0, 1.0]), size=(resamples, k))
        hits = np.sum(np.abs(d @ signs.T) >= observed[:, None] - 1e-9, axis=1)
        p = (hits + 1) / (resamples + 1)
    return np.where(observed == 0, 1.0, p)


def power(
    effect: Effect,
    scenes: int,
    trials_per_scene: int,
    inference: str = "scenes",
    alpha: float = 0.05,
    sims: int = 2000,
    seed: int = 0,
    threshold: int = DEFAULT_THRESHOLD,
    resamples: int = 1000,
) -> DesignPower:
    """Simulated power of the harness's test for `inference` with this design."""
    if scenes < 1 or trials_per_scene < 1:
        raise ValueError("scenes and trials per scene must be >= 1")
    rng = np.random.Generator(np.random.PCG64([seed, scenes, trials_per_scene]))
    b, c, (wins_a, wins_b) = simulate_counts(effect, scenes, trials_per_scene, sims, rng)
    if inference == "scenes":
        p = _mcnemar_p(b.sum(1), c.sum(1), threshold)
    elif inference == "population":
        p = _sign_flip_p((b - c).astype(float), rng, resamples)
    else:
        raise ValueError(f"inference must be 'scenes' or 'population', got {inference!r}")
    rate = float(np.mean(p < alpha))
    trials = sims * scenes * trials_per_scene
    return DesignPower(
        scenes,
        trials_per_scene,
        inference,
        rate,
        math.sqrt(rate * (1 - rate) / sims),
        sims,
        wins_a / trials,
        wins_b / trials,
        float(b.sum() + c.sum()) / trials,
    )


SCENE_GRID = (5, 8, 10, 12, 15, 20, 25, 30, 40, 50, 60, 75, 100, 120, 150, 200, 300, 400, 600)


def search(
    effect: Effect,
    budget: int,
    inference: str,
    alpha: float = 0.05,
    target: float = 0.8,
    sims: int = 1000,
    seed: int = 0,
    scene_grid: Sequence[int] = SCENE_GRID,
) -> tuple[list[DesignPower], DesignPower | None]:
    """Designs (K scenes x T trials) with K T <= budget, T = budget // K, for the scene counts
    of `scene_grid`; returns them all and the cheapest that reaches `target` power (None when
    none does)."""
    designs = [
        power(effect, k, budget // k, inference, alpha, sims, seed)
        for k in scene_grid
        if budget // k >= 1
    ]
    reaching = [d for d in designs if d.power >= target]
    best = min(reaching, key=lambda d: (d.rollouts, -d.power)) if reaching else None
    return designs, best


def effect_from_pilot(frame_a: Any, frame_b: Any) -> tuple[Effect, dict[str, float]]:
    """Estimate the planning inputs from two paired pilot runs (their trials frames, aligned by
    key): mean rates, scene dispersion (one-way ANOVA ICC of A's outcomes by scene), the spread
    of the per-scene gap beyond its binomial noise, and the discordance."""
    merged = frame_a.merge(frame_b, on=["key", "task", "episode"], suffixes=("_a", "_b"))
    if len(merged) == 0:
        raise ValueError("the pilot runs share no trial keys")
    ya = merged["success_a"].astype(float).to_numpy()
    yb = merged["success_b"].astype(float).to_numpy()
    scene = (merged["task"].astype(str) + "/" + merged["episode"].astype(str)).to_numpy()
    groups = {s: np.flatnonzero(scene == s) for s in dict.fromkeys(scene)}
    k = len(groups)
    m = len(ya) / k
    means_a = np.array([ya[i].mean() for i in groups.values()])
    gaps = np.array([yb[i].mean() - ya[i].mean() for i in groups.values()])
    pa, pb = float(ya.mean()), float(yb.mean())
    within = sum(float(((ya[i] - ya[i].mean()) ** 2).sum()) for i in groups.values())
    msw = within / max(1, len(ya) - k)
    msb = m * float(((means_a - pa) ** 2).sum()) / max(1, k - 1)
    icc = max(0.0, (msb - msw) / (msb + (m - 1) * msw)) if msb + msw > 0 else 0.0
    # the part of the per-scene gaps' spread that their own sampling noise (the paired
    # differences' within-scene variance over m trials) does not explain
    diffs = yb - ya
    noise = float(np.mean([np.var(diffs[i], ddof=1) / len(i) if len(i) > 1 else 0.0
                           for i in groups.values()]))  # fmt: skip
    effect_sd = math.sqrt(max(0.0, float(np.var(gaps, ddof=1)) - noise)) if k > 1 else 0.0
    disc = float(np.mean(ya != yb))
    eps = 1e-3
    effect = Effect(
        float(np.clip(pa, eps, 1 - eps)),
        float(np.clip(pb, eps, 1 - eps)),
        min(icc, 0.95),
        effect_sd,
        None,
    )
    low, high = effect.discordance_range
    effect = Effect(
        effect.rate_a, effect.rate_b, effect.dispersion, effect.effect_sd,
        float(np.clip(disc, low, high)),
    )  # fmt: skip
    return effect, {
        "pilot_scenes": float(k),
        "pilot_trials_per_scene": m,
        "rate_a": pa,
        "rate_b": pb,
        "dispersion": icc,
        "effect_sd": effect_sd,
        "discordance": disc,
    }
