"""Learning-curve metrics and statistics for `pfdrl compare` (defined in docs/compare.md).

All functions are pure numpy / scipy over explicit shapes:
  curve [T]      mean episode return per UAV, one value per training episode;
  values [S]     one number per seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

BLOCK = 10  # the paper: "the average of each ten episodes ... is recorded as ... one training episode"


def block_means(curve: np.ndarray, block: int = BLOCK) -> np.ndarray:
    """[T] -> [ceil(T / block)] means of consecutive blocks (the paper's curve points)."""
    curve = np.asarray(curve, dtype=np.float64)
    n = -(-len(curve) // block)
    pad = np.full(n * block - len(curve), np.nan)
    return np.nanmean(np.concatenate([curve, pad]).reshape(n, block), axis=1)


def final_return(curve: np.ndarray, tail: float = 0.1) -> float:
    """Average return: the mean over the last `tail` fraction of episodes (at least one)."""
    curve = np.asarray(curve, dtype=np.float64)
    k = max(1, int(round(len(curve) * tail)))
    return float(curve[-k:].mean())


@dataclass(frozen=True)
class Convergence:
    episode: int | None  # T_conv, or None when the curve never settles
    start: float
    final: float
    threshold: float
    settled: bool  # the tail stays within +-band of the final level


def convergence_episode(curve: np.ndarray, rise: float = 0.9, band: float = 0.05, block: int = BLOCK,
                        tail: float = 0.1) -> Convergence:
    """T_conv: the first episode from which the block-averaged curve stays past `rise` of the way
    from its start level (first block) to its final level (mean of the last `tail` of episodes).

    Reported as the first episode of that block, so a curve that jumps to its final level at
    episode 120 gives 120. `settled` says whether the blocks of the tail stay within +-`band`
    (relative to |final|) of the final level; if not, the run has not converged and `episode`
    is None.
    """
    pts = block_means(curve, block)
    start, final = float(pts[0]), final_return(curve, tail)
    threshold = start + rise * (final - start)
    sign = 1.0 if final >= start else -1.0
    past = sign * (pts - threshold) >= 0  # [P] at or beyond the threshold
    # first block from which every later block is past the threshold
    stays = np.flip(np.logical_and.accumulate(np.flip(past)))
    k_tail = max(1, int(round(len(pts) * tail)))
    tol = band * max(abs(final), 1e-12)
    settled = bool(np.all(np.abs(pts[-k_tail:] - final) <= tol))
    if not stays.any() or not settled:
        return Convergence(None, start, final, threshold, settled)
    return Convergence(int(np.argmax(stays)) * block, start, final, threshold, settled)


def threshold_episode(curve: np.ndarray, target: float, block: int = BLOCK) -> int | None:
    """Time to threshold (`--convergence threshold`): first block from which the curve stays >= target."""
    pts = block_means(curve, block)
    stays = np.flip(np.logical_and.accumulate(np.flip(pts >= target)))
    return int(np.argmax(stays)) * block if stays.any() else None


def return_gain(r_new: float, r_base: float) -> float:
    """(R_pf - R_base) / |R_base| (Table 1's average-return gain)."""
    return (r_new - r_base) / abs(r_base)


def convergence_gain(t_base: float, t_new: float) -> float:
    """T_base / T_pf - 1 (Table 1's convergence-rate gain; 115.4% = 2.154x faster)."""
    return t_base / t_new - 1.0


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy's 25% trimmed mean)."""
    return float(stats.trim_mean(np.asarray(values, dtype=np.float64), 0.25))


def bootstrap_ci(values: np.ndarray, statistic=np.mean, confidence: float = 0.95, n_resamples: int = 2000,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap CI of a one-sample statistic over seeds."""
    x = np.asarray(values, dtype=np.float64)
    if len(x) < 2 or np.all(x == x[0]):
        v = float(statistic(x))
        return v, v
    res = stats.bootstrap((x,), statistic, confidence_level=confidence, n_resamples=n_resamples,
                          method="percentile", random_state=np.random.default_rng(seed), vectorized=False)
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def gain_ci(new: np.ndarray, base: np.ndarray, kind: str = "return", confidence: float = 0.95,
            n_resamples: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """The gain of mean(new) over mean(base) with a percentile bootstrap CI (seeds resampled
    independently within each algorithm: a stratified bootstrap). kind: "return" | "convergence"."""
    new, base = np.asarray(new, dtype=np.float64), np.asarray(base, dtype=np.float64)

    def stat(a: np.ndarray, b: np.ndarray) -> float:
        if kind == "return":
            return return_gain(float(np.mean(a)), float(np.mean(b)))
        return convergence_gain(float(np.mean(b)), float(np.mean(a)))

    point = stat(new, base)
    if len(new) < 2 or len(base) < 2:
        return point, point, point
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, len(new), size=(n_resamples, len(new)))
    ib = rng.integers(0, len(base), size=(n_resamples, len(base)))
    boots = np.array([stat(new[i], base[j]) for i, j in zip(ia, ib, strict=True)])
    boots = boots[np.isfinite(boots)]
    lo, hi = np.percentile(boots, [50 * (1 - confidence), 100 - 50 * (1 - confidence)])
    return point, float(lo), float(hi)


def probability_of_improvement(new: np.ndarray, base: np.ndarray) -> float:
    """P(X_new > X_base) + 0.5 P(=) estimated as the Mann-Whitney U statistic / (n m)."""
    new, base = np.asarray(new, dtype=np.float64), np.asarray(base, dtype=np.float64)
    u = stats.mannwhitneyu(new, base, alternative="two-sided").statistic
    return float(u / (len(new) * len(base)))


def summarize(values: np.ndarray, seed: int = 0) -> dict[str, float | int]:
    """Mean, IQM, 95% percentile-bootstrap CI of the mean, min, max, n over seeds."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"n": 0}
    lo, hi = bootstrap_ci(x, seed=seed)
    return {"n": int(len(x)), "mean": float(x.mean()), "iqm": iqm(x), "ci_low": lo, "ci_high": hi,
            "min": float(x.min()), "max": float(x.max())}
