"""Evaluation metrics with intervals (SPEC 10): Wilson for rates, Student t for means."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats

from formation.kernels import CAUSES


def wilson(successes: int, trials: int, confidence: float = 0.95) -> list[float]:
    """Wilson score interval of a rate, [lo, hi]."""
    if trials == 0:
        return [math.nan, math.nan]
    ci = stats.binomtest(successes, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return [float(ci.low), float(ci.high)]


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> tuple[float, list[float]]:
    """Mean and its Student-t interval; nan where fewer than two values."""
    x = np.asarray(values, dtype=float)
    if len(x) == 0:
        return math.nan, [math.nan, math.nan]
    mean = float(x.mean())
    if len(x) < 2 or float(x.std()) == 0.0:
        return mean, [mean, mean] if len(x) >= 2 else [math.nan, math.nan]
    lo, hi = stats.t.interval(confidence, len(x) - 1, loc=mean, scale=stats.sem(x))
    return mean, [float(lo), float(hi)]


def summarize(episodes: list[dict], seed: int, dt: float) -> dict:
    """``metrics.json`` from per-episode rows (see :func:`formation.evaluate.run_episodes`).

    Path cost, stability and steps are means over the successful episodes (a failed episode is cut
    short, so its path and length are not comparable); ``stability_all_mean`` covers every episode.
    """
    n = len(episodes)
    ok = [e for e in episodes if e["success"]]
    wins = len(ok)
    metrics: dict = {"episodes": n, "seed": seed, "success_rate": wins / n if n else math.nan,
                     "success_ci95": wilson(wins, n)}
    for key, rows in (("path_cost", ok), ("stability", ok), ("steps", ok), ("stability_all", episodes),
                      ("min_clearance", episodes)):
        mean, ci = mean_ci([e[key.removesuffix("_all")] for e in rows])
        metrics[f"{key}_mean"], metrics[f"{key}_ci95"] = mean, ci
    metrics["collision_rate"] = {c: sum(e["collision"] == c for e in episodes) / n for c in CAUSES[1:]}
    metrics["timeout_rate"] = sum(e["timeout"] for e in episodes) / n
    metrics["seconds_mean"] = metrics["steps_mean"] * dt
    return metrics


def json_safe(value):
    """Replace nan and inf by None, recursively, so the JSON is standard."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
