"""Scoring closed-loop success: Wilson intervals, per-policy summaries, the scripted policy's
replay check and McNemar's exact test on paired initial conditions."""

from __future__ import annotations

import functools
import math

import numpy as np

from dmlram.core.errors import ContractError

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval for a binomial proportion (95% by default); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"{successes} successes out of {n}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # exactly 0 (1) when none (all) succeeded, where rounding would leave a hair off
    return (0.0 if successes == 0 else max(0.0, centre - half)), (1.0 if successes == n else min(1.0, centre + half))


def summarize(rows: list[dict]) -> dict:
    """Success rate with its 95% Wilson interval, mean steps to success over the successful
    episodes, the final object-to-target distance and, where the rows say, which object each
    episode lifted (named, other, nothing) and the fingertips' median closest approach to each
    object, over per-episode results."""
    n, k = len(rows), sum(r["success"] for r in rows)
    lo, hi = wilson_interval(k, n)
    steps = [r["steps_to_success"] for r in rows if r["success"] and r["steps_to_success"] is not None]
    dist = np.array([r["final_distance_m"] for r in rows], float)
    out = {
        "episodes": n, "successes": k, "success_rate": round(k / n, 4) if n else None,
        "success_ci95": [round(lo, 4), round(hi, 4)],
        "mean_steps_to_success": round(float(np.mean(steps)), 2) if steps else None,
        "final_distance_m": {"mean": round(float(dist.mean()), 4), "median": round(float(np.median(dist)), 4)}
        if n else None,
    }
    if rows and "outcome" in rows[0]:  # the grounding evaluation: which object was lifted, and how near each came
        out["outcomes"] = {k: sum(r["outcome"] == k for r in rows) for k in ("named", "other", "nothing")}
        closest = np.array([r["closest_m"] for r in rows], float)
        out["closest_m_median"] = {name: round(float(np.median(closest[:, j])), 4)
                                   for j, name in enumerate(("named", "other")[:closest.shape[1]])}
    if rows and "recorded_success" in rows[0]:
        mismatch = [r["source_id"] for r in rows if r["success"] != r["recorded_success"]]
        out["recorded_successes"] = sum(r["recorded_success"] for r in rows)
        out["reproduces_recorded"] = not mismatch
        out["mismatches"] = mismatch
    out["per_episode"] = rows
    return out


def check_scripted(dataset: str, summary: dict) -> None:
    """The replayed scripted policy must reach fetch's recorded outcome on every episode: if it
    does not, the closed loop no longer replays the episodes (scene code, physics or seeds moved
    since fetch) and every learned policy's number would be measured in a different world."""
    if summary.get("reproduces_recorded", True):
        return
    raise ContractError(
        f"{dataset}: replaying the scripted policy does not reproduce fetch's recorded success on "
        f"{len(summary['mismatches'])} of {summary['episodes']} test episodes ({', '.join(summary['mismatches'][:5])}); "
        f"the simulation changed since fetch: re-fetch with `dvc repro --force fetch@{dataset}`, then `dvc repro`")


def mcnemar(a_rows: list[dict], b_rows: list[dict]) -> dict:
    """Success of two policies from the same initial conditions, paired: McNemar's exact test
    (two-sided binomial test on the discordant episodes: only a succeeded vs only b did)."""
    from scipy.stats import binomtest

    by_id = {r["source_id"]: r["success"] for r in b_rows}
    pairs = [(r["success"], by_id[r["source_id"]]) for r in a_rows if r["source_id"] in by_id]
    only_a = sum(a and not b for a, b in pairs)
    only_b = sum(b and not a for a, b in pairs)
    discordant = only_a + only_b
    p = binomtest(only_a, discordant, 0.5).pvalue if discordant else 1.0
    out = {"episodes": len(pairs), "both": sum(a and b for a, b in pairs), "only_first": only_a,
           "only_second": only_b, "neither": sum(not a and not b for a, b in pairs),
           "success_difference": round((only_a - only_b) / len(pairs), 4) if pairs else None,
           "mcnemar_exact_p": round(float(p), 4)}
    if pairs:  # what this many conditions can detect, for the effect stated before the run (not the one observed)
        out["design"] = design(len(pairs))
    return out


# The closed loop's comparisons as designed before any run: a difference worth detecting is the
# first policy succeeding in 30 points more of the conditions, where the other alone succeeds in
# 5% of them (discordant in the first's favour in 35%, in the other's in 5%), at the 5% level.
# Power at the effect observed is not reported: post hoc, it says nothing the p-value does not.
DESIGN_EFFECT, DESIGN_AGAINST = 0.30, 0.05


def design(conditions: int) -> dict:
    """The stated design's power at `conditions` paired conditions, and the conditions 80% needs."""
    first = DESIGN_EFFECT + DESIGN_AGAINST
    return {"effect": DESIGN_EFFECT, "other_alone": DESIGN_AGAINST,
            "power": round(mcnemar_power(first, DESIGN_AGAINST, conditions), 3),
            "conditions_for_80pct_power": conditions_for_power(first, DESIGN_AGAINST)}


# cached: every comparison of a stage asks for the same design, and each answer takes ~0.2 s of scipy calls
@functools.cache
def mcnemar_power(p_first: float, p_second: float, n: int, alpha: float = 0.05) -> float:
    """The exact power of McNemar's exact test (two-sided, level `alpha`) with `n` paired
    conditions, when a condition is discordant in the first policy's favour with probability
    `p_first` and in the second's with `p_second`: the number discordant is binomial (n,
    p_first + p_second), and given it the first's share is binomial (that, p_first / both)."""
    from scipy.stats import binom

    discordant = p_first + p_second
    if discordant <= 0:
        return 0.0
    share = p_first / discordant
    power = 0.0
    for d in range(1, n + 1):
        p_d = binom.pmf(d, n, discordant)
        if p_d < 1e-12:
            continue
        k = np.arange(d + 1)
        # the exact two-sided p-value at 0.5 (scipy's binomtest, vectorised over k)
        pvalue = np.minimum(1.0, 2 * np.minimum(binom.cdf(k, d, 0.5), binom.sf(k - 1, d, 0.5)))
        power += p_d * binom.pmf(k[pvalue < alpha], d, share).sum()
    return float(power)


@functools.cache
def conditions_for_power(p_first: float, p_second: float, target: float = 0.8, most: int = 2000) -> int | None:
    """The fewest paired conditions at which `mcnemar_power` reaches `target` (None: not within
    `most`), by doubling then bisection (power grows with n, up to the test's discreteness)."""
    low, high = 1, 8
    while mcnemar_power(p_first, p_second, high) < target:
        low, high = high, high * 2
        if high > most:
            return None
    while high - low > max(1, high // 50):  # within 2%: the test's discreteness makes power jagged in n
        mid = (low + high) // 2
        low, high = (mid, high) if mcnemar_power(p_first, p_second, mid) < target else (low, mid)
    return high
