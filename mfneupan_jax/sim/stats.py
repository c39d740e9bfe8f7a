"""Statistics for closed-loop results: how much ten (or sixty) seeds can say.

Outcomes in the dynamic worlds flip seed by seed with small changes to the planner, so a
difference of one or two episodes in ten is usually noise. These helpers put numbers on that:

* :func:`wilson_interval`: confidence interval of a success (or collision) rate, the Wilson score
  interval, which stays inside ``[0, 1]`` and behaves at ``0/n`` and ``n/n``.
* :func:`mcnemar_exact`: two runs on the *same* seeds differ only on their discordant seeds
  (success in one, failure in the other). Under "no difference" each discordant seed is a fair
  coin, so the two-sided exact p-value is the binomial tail ``P(X <= min(b, c))`` doubled
  (capped at 1), ``X ~ Bin(b + c, 1/2)``.
* :func:`compare_episodes`: per-seed comparison of two episode lists (``run_irsim.py`` /
  ``run_suite.py`` JSON), including the ratio of total path lengths on the seeds both complete,
  with a seeded bootstrap interval over those seeds.

Pure numpy and the standard library; no simulator needed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from statistics import NormalDist
from typing import Any

import numpy as np

__all__ = ["outcome", "wilson_interval", "mcnemar_exact", "compare_episodes", "comparison_markdown",
           "two_proportion_p", "compare_unpaired", "unpaired_markdown"]


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float] | None:
    """Wilson score interval of a binomial proportion ``k / n``; ``None`` when ``n == 0``.

    With ``z`` the two-sided normal quantile, ``p = k / n``::

        centre = (p + z^2 / (2 n)) / (1 + z^2 / n)
        half   = z / (1 + z^2 / n) * sqrt(p (1 - p) / n + z^2 / (4 n^2))

    Raises:
      ValueError: ``k`` outside ``[0, n]`` or ``confidence`` outside ``(0, 1)``.
    """
    k, n = int(k), int(n)
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n, got k={k}, n={n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"wilson_interval: confidence must lie in (0, 1), got {confidence}")
    if n == 0:
        return None
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z / den * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n))
    # (exact ends at 0/n and n/n, where rounding would leave 1 - 1e-16)
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts ``b`` and ``c``.

    ``b``: seeds where only the first run succeeded; ``c``: only the second. 1.0 when there is no
    discordant seed.
    """
    b, c = int(b), int(c)
    if b < 0 or c < 0:
        raise ValueError(f"mcnemar_exact: counts must be >= 0, got {b}, {c}")
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def outcome(e: Mapping[str, Any]) -> str:
    """``"success"``, ``"collision"`` or ``"timeout"`` of an episode dict."""
    return "success" if e["success"] else "collision" if e["collision"] else "timeout"


def _counts(eps: Sequence[Mapping[str, Any]], confidence: float) -> dict[str, Any]:
    """Success / collision / timeout counts of ``eps`` with Wilson intervals of the two rates."""
    n = len(eps)
    k_s = sum(bool(e["success"]) for e in eps)
    k_c = sum(bool(e["collision"]) for e in eps)
    return {"episodes": n, "success": k_s, "collision": k_c,
            "timeout": sum(outcome(e) == "timeout" for e in eps),
            "success_rate_ci": wilson_interval(k_s, n, confidence),
            "collision_rate_ci": wilson_interval(k_c, n, confidence)}


def compare_episodes(
    a: Sequence[Mapping[str, Any]],
    b: Sequence[Mapping[str, Any]],
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, Any]:
    """Paired comparison of two episode lists on the seeds they share.

    Args:
      a, b: episode dicts with ``seed``, ``success``, ``collision``, ``path_length_m``.
      confidence: level of the Wilson and bootstrap intervals.
      n_boot: bootstrap resamples of the both-complete seeds (0: no interval).
      seed: bootstrap generator seed (the result is deterministic).

    Returns:
      A dict: ``seeds`` (shared, sorted), per run ``a`` / ``b`` the success / collision /
      timeout counts with Wilson intervals of the success and collision rates; the discordant
      seeds (``only_a_success``, ``only_b_success``, the same for collisions) and the McNemar
      p-values; ``path`` on the seeds both complete: ``seeds``, totals, ``ratio`` (``b / a - 1``
      of the totals), the bootstrap interval of that ratio and the median per-seed ratio; and
      ``per_seed`` rows ``(seed, outcome_a, outcome_b, path_a, path_b)``.

    Raises:
      ValueError: a seed repeated within one list, or no shared seed.
    """
    def by_seed(eps, name):
        out = {}
        for e in eps:
            s = int(e["seed"])
            if s in out:
                raise ValueError(f"compare_episodes: seed {s} appears twice in run {name}")
            out[s] = e
        return out

    A, B = by_seed(a, "a"), by_seed(b, "b")
    seeds = sorted(set(A) & set(B))
    if not seeds:
        raise ValueError("compare_episodes: the two runs share no seed")

    def counts(E):
        return _counts([E[s] for s in seeds], confidence)

    def discordant(key):
        only_a = [s for s in seeds if A[s][key] and not B[s][key]]
        only_b = [s for s in seeds if B[s][key] and not A[s][key]]
        return only_a, only_b

    sa, sb = discordant("success")
    ca, cb = discordant("collision")
    both = [s for s in seeds if A[s]["success"] and B[s]["success"]]
    pa = np.asarray([float(A[s]["path_length_m"]) for s in both])
    pb = np.asarray([float(B[s]["path_length_m"]) for s in both])
    path: dict[str, Any] = {"seeds": both, "total_a_m": float(pa.sum()), "total_b_m": float(pb.sum()),
                            "ratio": None, "ratio_ci": None, "median_seed_ratio": None}
    if both:
        path["ratio"] = float(pb.sum() / pa.sum() - 1.0)
        path["median_seed_ratio"] = float(np.median(pb / pa) - 1.0)
        if n_boot > 0 and len(both) > 1:
            rng = np.random.default_rng(seed)
            idx = rng.integers(0, len(both), (int(n_boot), len(both)))
            boot = pb[idx].sum(axis=1) / pa[idx].sum(axis=1) - 1.0
            lo, hi = np.quantile(boot, [(1 - confidence) / 2, (1 + confidence) / 2])
            path["ratio_ci"] = (float(lo), float(hi))
    return {
        "seeds": seeds,
        "confidence": confidence,
        "a": counts(A),
        "b": counts(B),
        "only_a_success": sa,
        "only_b_success": sb,
        "success_p_value": mcnemar_exact(len(sa), len(sb)),
        "only_a_collision": ca,
        "only_b_collision": cb,
        "collision_p_value": mcnemar_exact(len(ca), len(cb)),
        "path": path,
        "per_seed": [(s, outcome(A[s]), outcome(B[s]), float(A[s]["path_length_m"]),
                      float(B[s]["path_length_m"])) for s in seeds],
    }


def two_proportion_p(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided p-value of the pooled two-proportion z-test of ``k1 / n1`` against ``k2 / n2``
    (1.0 when the pooled rate is 0 or 1: nothing to tell apart)."""
    if min(n1, n2) < 1:
        raise ValueError("two_proportion_p needs n1, n2 >= 1")
    pool = (k1 + k2) / (n1 + n2)
    var = pool * (1 - pool) * (1 / n1 + 1 / n2)
    if var <= 0:
        return 1.0
    z = abs(k1 / n1 - k2 / n2) / math.sqrt(var)
    return float(math.erfc(z / math.sqrt(2)))


def compare_unpaired(
    a: Sequence[Mapping[str, Any]],
    b: Sequence[Mapping[str, Any]],
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, Any]:
    """Comparison of two runs as samples, not seed by seed (two simulators draw different
    scenes from the same seed): success / collision / timeout of every episode of each with
    Wilson intervals, two-proportion p-values of the success and collision rates, and the mean
    path length of the successes, ``b / a - 1`` with a bootstrap interval (each run resampled on
    its own). Same keys as :func:`compare_episodes` where they mean the same (``a``, ``b``,
    ``success_p_value``, ``collision_p_value``, ``path``), with ``paired: False``."""
    if not a or not b:
        raise ValueError("compare_unpaired: a run without episodes")
    ca, cb = _counts(a, confidence), _counts(b, confidence)
    pa = np.asarray([float(e["path_length_m"]) for e in a if e["success"]])
    pb = np.asarray([float(e["path_length_m"]) for e in b if e["success"]])
    path: dict[str, Any] = {"successes_a": int(pa.size), "successes_b": int(pb.size),
                            "mean_a_m": float(pa.mean()) if pa.size else None,
                            "mean_b_m": float(pb.mean()) if pb.size else None,
                            "ratio": None, "ratio_ci": None}
    if pa.size and pb.size:
        path["ratio"] = float(pb.mean() / pa.mean() - 1.0)
        if n_boot > 0 and min(pa.size, pb.size) > 1:
            rng = np.random.default_rng(seed)
            ma = pa[rng.integers(0, pa.size, (int(n_boot), pa.size))].mean(1)
            mb = pb[rng.integers(0, pb.size, (int(n_boot), pb.size))].mean(1)
            lo, hi = np.quantile(mb / ma - 1.0, [(1 - confidence) / 2, (1 + confidence) / 2])
            path["ratio_ci"] = (float(lo), float(hi))
    return {
        "paired": False,
        "confidence": confidence,
        "a": ca,
        "b": cb,
        "success_p_value": two_proportion_p(ca["success"], ca["episodes"], cb["success"], cb["episodes"]),
        "collision_p_value": two_proportion_p(ca["collision"], ca["episodes"], cb["collision"],
                                              cb["episodes"]),
        "path": path,
    }


def unpaired_markdown(results: Mapping[str, Mapping[str, Any]], name_a: str, name_b: str) -> str:
    """A Markdown table of :func:`compare_unpaired` results, one row per world."""
    rows, pct = [], 95
    for world, r in results.items():
        pct = int(round(100 * r["confidence"]))

        def cell(c):
            s, k = c["success_rate_ci"], c["collision_rate_ci"]
            return (f"{c['success']}/{c['collision']}/{c['timeout']} of {c['episodes']} "
                    f"(success {s[0]:.2f}-{s[1]:.2f}, collision {k[0]:.2f}-{k[1]:.2f})")

        p = r["path"]
        path = "-" if p["ratio"] is None else f"{p['ratio']:+.1%}" + (
            f" ({p['ratio_ci'][0]:+.1%} .. {p['ratio_ci'][1]:+.1%})" if p["ratio_ci"] else "")
        rows.append(f"| {world} | {cell(r['a'])} | {cell(r['b'])} | {r['success_p_value']:.3g} | "
                    f"{r['collision_p_value']:.3g} | {path} |")
    head = (f"| world | {name_a}: success/collision/timeout ({pct} % CI) | {name_b}: the same | "
            f"p (success, two-proportion) | p (collision) | mean path of successes {name_b} / "
            f"{name_a} - 1 ({pct} % bootstrap CI) |")
    return "\n".join([head, "|---|---|---|---|---|---|", *rows]) + "\n"


def comparison_markdown(results: Mapping[str, Mapping[str, Any]], name_a: str, name_b: str) -> str:
    """A Markdown table of :func:`compare_episodes` results, one row per world: seeds, success /
    collision / timeout of both runs with Wilson intervals, the McNemar p of the success
    difference, and the path ratio ``b / a - 1`` on the seeds both complete with its interval."""
    pct = None
    rows = []
    for world, r in results.items():
        pct = int(round(100 * r["confidence"]))

        def cell(c):
            lo, hi = c["success_rate_ci"]
            return f"{c['success']}/{c['collision']}/{c['timeout']} ({lo:.2f}-{hi:.2f})"

        p = r["path"]
        if p["ratio"] is None:
            path = "-"
        else:
            ci = p["ratio_ci"]
            path = f"{p['ratio']:+.1%}" + (f" ({ci[0]:+.1%} .. {ci[1]:+.1%})" if ci else "")
            path += f", {len(p['seeds'])} seeds"
        rows.append(f"| {world} | {len(r['seeds'])} | {cell(r['a'])} | {cell(r['b'])} | "
                    f"{r['success_p_value']:.3g} | {path} |")
    head = (f"| world | seeds | {name_a}: success/collision/timeout (success {pct} % CI) | "
            f"{name_b}: success/collision/timeout (success {pct} % CI) | McNemar p (success) | "
            f"path {name_b} / {name_a} - 1 ({pct} % bootstrap CI) |")
    return "\n".join([head, "|---|---|---|---|---|---|", *rows]) + "\n"
