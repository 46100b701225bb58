"""Intervals across episodes and across seeds, per group, and differences between groups (scipy).

Across episodes: the episodes of a group's evaluations pooled (Wilson for the success rate, Student t for
the means over successful episodes): with one evaluation this is exactly the job's ``metrics.json``.
Across seeds: one value per evaluation (a training seed, or an evaluation seed), then a Student t interval
over those values; it needs two seeds at least.

Differences against a reference group: success rates with Newcombe's interval, the paired version (his
method 10, Wilson scores with the phi correlation of the pairs) when both groups flew the same episodes
(same split, evaluation seed and episode index, and the same training seeds where both have several), else
the independent version; means over successful episodes with a Welch t interval; per-seed values with a
Welch t interval (a one-sample t interval where one side has a single seed).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from formation.kernels import CAUSES
from formation.metrics import mean_ci, wilson

from .load import Study

HEADLINE = ("success", "path_cost", "stability", "steps")
"""The Table 2 metrics: success rate (fraction), path cost (m, all UAVs), stability score (0..1), steps."""
MEANS = ("path_cost", "stability", "steps")
"""Means over the successful episodes (a failed episode is cut short: SPEC 10)."""
PAIR_KEY = ["split", "eval_seed", "episode"]


def t_interval(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """Mean and Student t interval of per-seed values; nan bounds below two values (width 0 when all equal)."""
    x = np.asarray([v for v in values if v == v], dtype=float)
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    mean, (lo, hi) = mean_ci(x, confidence)
    return mean, lo, hi


def group_summary(study: Study, confidence: float = 0.95) -> pd.DataFrame:
    """One row per group: seeds (evaluations), episodes, and for each headline metric its value with the
    interval across episodes (``x``, ``x_lo``, ``x_hi``) and the mean over seeds with its t interval
    (``x_seeds``, ``x_seeds_lo``, ``x_seeds_hi``). Success is a fraction; collision and time-out rates too."""
    evals, episodes = study.evaluations(), study.unique_episodes()
    rows = []
    for group in study.groups:
        ev, ep = evals[evals["group"] == group], episodes[episodes["group"] == group]
        ok = ep[ep["success"].astype(bool)]
        row = {"group": group, "controller": ev["controller"].iloc[0], "arm": ev["arm"].iloc[0],
               "seeds": len(ev), "episodes": len(ep), "successes": len(ok)}
        row["success"] = len(ok) / len(ep) if len(ep) else math.nan
        row["success_lo"], row["success_hi"] = wilson(len(ok), len(ep), confidence)
        for key in MEANS:
            row[key], (row[f"{key}_lo"], row[f"{key}_hi"]) = mean_ci(ok[key].to_numpy(float), confidence)
        for key, column in (("success", "success_rate"), *((k, f"{k}_mean") for k in MEANS)):
            row[f"{key}_seeds"], row[f"{key}_seeds_lo"], row[f"{key}_seeds_hi"] = t_interval(ev[column], confidence)
        for cause in CAUSES[1:]:
            row[f"collision_{cause}"] = float((ep["collision"] == cause).mean()) if len(ep) else math.nan
        row["timeout"] = float(ep["timeout"].astype(bool).mean())
        rows.append(row)
    return pd.DataFrame(rows)


def newcombe_paired(both: int, only_a: int, only_b: int, neither: int,
                    confidence: float = 0.95) -> tuple[float, float, float]:
    """Difference p_a - p_b of two success rates measured on the same episodes, with Newcombe's (1998)
    method-10 interval. Counts: episodes both succeed, only A, only B, neither. Returns (diff, lo, hi)."""
    n = both + only_a + only_b + neither
    if n == 0:
        return math.nan, math.nan, math.nan
    p_a, p_b = (both + only_a) / n, (both + only_b) / n
    l_a, u_a = wilson(both + only_a, n, confidence)
    l_b, u_b = wilson(both + only_b, n, confidence)
    denom = (both + only_a) * (only_b + neither) * (both + only_b) * (only_a + neither)
    phi = (both * neither - only_a * only_b) / math.sqrt(denom) if denom > 0 else 0.0
    diff = p_a - p_b
    dl = (p_a - l_a) ** 2 - 2 * phi * (p_a - l_a) * (u_b - p_b) + (u_b - p_b) ** 2
    du = (u_a - p_a) ** 2 - 2 * phi * (u_a - p_a) * (p_b - l_b) + (p_b - l_b) ** 2
    return diff, max(-1.0, diff - math.sqrt(max(dl, 0.0))), min(1.0, diff + math.sqrt(max(du, 0.0)))


def newcombe_independent(wins_a: int, n_a: int, wins_b: int, n_b: int,
                         confidence: float = 0.95) -> tuple[float, float, float]:
    """Difference p_a - p_b of two independent success rates with Newcombe's hybrid Wilson score interval."""
    if n_a == 0 or n_b == 0:
        return math.nan, math.nan, math.nan
    p_a, p_b = wins_a / n_a, wins_b / n_b
    (l_a, u_a), (l_b, u_b) = wilson(wins_a, n_a, confidence), wilson(wins_b, n_b, confidence)
    diff = p_a - p_b
    return diff, diff - math.hypot(p_a - l_a, u_b - p_b), diff + math.hypot(u_a - p_a, p_b - l_b)


def welch(a, b, confidence: float = 0.95) -> tuple[float, float, float]:
    """Difference of means mean(a) - mean(b) with a Welch t interval; a one-sample t interval of a - b[0]
    (or a[0] - b) where one side has a single value; nan where neither side has two."""
    a = np.asarray([v for v in a if v == v], dtype=float)
    b = np.asarray([v for v in b if v == v], dtype=float)
    if len(a) == 0 or len(b) == 0:
        return math.nan, math.nan, math.nan
    diff = float(a.mean() - b.mean())
    if len(a) < 2 and len(b) < 2:
        return diff, math.nan, math.nan
    if len(b) == 1 or len(a) == 1:
        _, lo, hi = t_interval(a - b[0] if len(b) == 1 else a[0] - b, confidence)
        return diff, lo, hi
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    se = math.sqrt(va + vb)
    if se == 0:
        return diff, diff, diff
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    half = float(stats.t.ppf(0.5 + confidence / 2, dof)) * se
    return diff, diff - half, diff + half


def pair_episodes(a: pd.DataFrame, b: pd.DataFrame, columns: tuple[str, ...] = ("success",)) -> pd.DataFrame | None:
    """The episodes of two groups matched one to one (same split, evaluation seed, episode; and training seed
    where both groups have several evaluations), ``columns`` of each side suffixed ``_a`` / ``_b``, or None when
    they did not fly the same episodes."""
    for key in (PAIR_KEY, ["seed", *PAIR_KEY]):
        if not set(key) <= set(a.columns) & set(b.columns):
            continue
        if a.duplicated(subset=key).any() or b.duplicated(subset=key).any():
            continue
        merged = a[[*key, *columns]].merge(b[[*key, *columns]], on=key, suffixes=("_a", "_b"))
        if len(merged) == len(a) == len(b):
            return merged
    return None


def newcombe_pairs(pairs: pd.DataFrame, confidence: float = 0.95) -> tuple[float, float, float]:
    """:func:`newcombe_paired` on episodes matched by :func:`pair_episodes` (``success_a``, ``success_b``): the
    success of A minus B's, (diff, lo, hi)."""
    a, b = pairs["success_a"].astype(bool), pairs["success_b"].astype(bool)
    return newcombe_paired(int((a & b).sum()), int((a & ~b).sum()), int((~a & b).sum()), int((~a & ~b).sum()),
                           confidence)


BOOTSTRAP = 2000
"""Resamples of the paired bootstrap."""


def _same_keys(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    keys_a, keys_b = set(map(tuple, a[PAIR_KEY].to_numpy())), set(map(tuple, b[PAIR_KEY].to_numpy()))
    return bool(keys_a) and keys_a == keys_b


def paired_bootstrap(a: pd.DataFrame, b: pd.DataFrame, confidence: float = 0.95,
                     resamples: int = BOOTSTRAP, seed: int = 0) -> tuple[float, float, float]:
    """Difference of success rates of two groups that flew the same episodes, possibly several times (one per
    training seed): per episode key the success averaged over the group's seeds, then a bootstrap over episode
    keys (percentile interval). Returns (diff, lo, hi)."""
    rate_a = a.groupby(PAIR_KEY)["success"].mean()
    rate_b = b.groupby(PAIR_KEY)["success"].mean().reindex(rate_a.index)
    d = (rate_a - rate_b).to_numpy(float)
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(resamples, len(d)))].mean(axis=1)
    lo, hi = np.quantile(means, [0.5 - confidence / 2, 0.5 + confidence / 2])
    return float(d.mean()), float(lo), float(hi)


def compare(study: Study, reference: str, confidence: float = 0.95) -> pd.DataFrame:
    """Each group against ``reference``: one row per (group, metric) with the group's value, the reference's,
    the difference (group - reference) and its interval across episodes (``lo``, ``hi``, ``method``), and the
    difference of the per-seed means with its interval (``seeds_diff``, ``seeds_lo``, ``seeds_hi``)."""
    episodes, evals = study.unique_episodes(), study.evaluations()
    ref_ep, ref_ev = episodes[episodes["group"] == reference], evals[evals["group"] == reference]
    rows = []
    for group in study.groups:
        if group == reference:
            continue
        ep, ev = episodes[episodes["group"] == group], evals[evals["group"] == group]
        pairs = pair_episodes(ep, ref_ep)
        if pairs is not None:
            diff, lo, hi = newcombe_pairs(pairs, confidence)
            method = f"Newcombe paired (method 10), {len(pairs)} paired episodes"
        elif _same_keys(ep, ref_ep):
            diff, lo, hi = paired_bootstrap(ep, ref_ep, confidence)
            method = (f"paired bootstrap over {len(ep[PAIR_KEY].drop_duplicates())} episodes ({BOOTSTRAP} "
                      "resamples, percentile; seeds averaged within an episode)")
        else:
            diff, lo, hi = newcombe_independent(int(ep["success"].sum()), len(ep), int(ref_ep["success"].sum()),
                                                len(ref_ep), confidence)
            method = "Newcombe independent (hybrid Wilson score): episodes not paired"
        row = {"group": group, "reference": reference, "metric": "success", "value": ep["success"].mean(),
               "reference_value": ref_ep["success"].mean(), "diff": diff, "lo": lo, "hi": hi, "method": method}
        rows.append(row | _seed_diff(ev["success_rate"], ref_ev["success_rate"], confidence))
        for key in MEANS:
            x = ep.loc[ep["success"].astype(bool), key]
            y = ref_ep.loc[ref_ep["success"].astype(bool), key]
            d, lo, hi = welch(x, y, confidence)
            rows.append({"group": group, "reference": reference, "metric": key,
                         "value": x.mean() if len(x) else math.nan, "reference_value": y.mean() if len(y) else math.nan,
                         "diff": d, "lo": lo, "hi": hi, "method": "Welch t over successful episodes"}
                        | _seed_diff(ev[f"{key}_mean"], ref_ev[f"{key}_mean"], confidence))
    return pd.DataFrame(rows)


def replication(study: Study, other: Study) -> pd.DataFrame:
    """Each evaluation of ``study`` beside the same job's same controller in ``other`` (the same jobs evaluated on
    other episodes, e.g. ``results/confirm.sh``'s against ``results/``), matched by the job's path below each root:
    one row per matched evaluation with ``success`` and its Wilson ``success_lo``/``_hi`` (its metrics.json's), the
    same for the other (``other_success``, ...), ``change`` (success - other_success), both evaluation seeds and
    ``name`` (the job's first path component: the arm's folder). Evaluations counted once (``Study.evaluations``);
    unmatched ones are left out."""
    theirs = {(Path(d).relative_to(other.root).as_posix()): m
              for d, m in zip(other.metrics["eval_dir"], other.metrics.to_dict("records"), strict=True)}
    rows = []
    for m in study.evaluations().to_dict("records"):
        o = theirs.get(Path(m["eval_dir"]).relative_to(study.root).as_posix())
        if o is None:
            continue
        row = {k: m[k] for k in ("job", "arm", "group", "seed", "controller", "eval_seed")}
        row["name"] = m["job"].split("/")[0] if m["controller"] == "ppo" else m["group"]
        row["other_eval_seed"] = o["eval_seed"]
        for prefix, src in (("", m), ("other_", o)):
            row |= {f"{prefix}success": src["success_rate"], f"{prefix}success_lo": src["success_lo"],
                    f"{prefix}success_hi": src["success_hi"]}
        row["change"] = row["success"] - row["other_success"]
        rows.append(row)
    columns = ["job", "arm", "group", "name", "seed", "controller", "eval_seed", "other_eval_seed", "success",
               "success_lo", "success_hi", "other_success", "other_success_lo", "other_success_hi", "change"]
    return pd.DataFrame(rows, columns=columns)


def _seed_diff(a: pd.Series, b: pd.Series, confidence: float) -> dict:
    d, lo, hi = welch(a, b, confidence) if len(a) > 1 or len(b) > 1 else (math.nan, math.nan, math.nan)
    return {"seeds_diff": d, "seeds_lo": lo, "seeds_hi": hi, "seeds": f"{len(a)} vs {len(b)}"}


# ---------------------------------------------------------------------------------------------- rollouts


def stability_over_time(steps: pd.DataFrame) -> pd.DataFrame:
    """Mean formation stability per (group, UAV, step) over episodes. Input: :meth:`Study.rollouts`."""
    return steps.groupby(["group", "uav", "step"], as_index=False)["stability"].mean()


def stability_by_trees(steps: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Per-UAV-step stability against the number of trees within the sensing radius: per (group, trees_near)
    the mean, a t interval across episodes (one mean per episode and tree count) and the number of UAV-steps."""
    per_episode = steps.groupby(["group", "job", "episode", "trees_near"], as_index=False)["stability"].mean()
    rows = []
    for (group, near), frame in per_episode.groupby(["group", "trees_near"]):
        mean, lo, hi = t_interval(frame["stability"], confidence)
        n = int(((steps["group"] == group) & (steps["trees_near"] == near)).sum())
        rows.append({"group": group, "trees_near": int(near), "stability": mean, "lo": lo, "hi": hi,
                     "episodes": len(frame), "uav_steps": n})
    return pd.DataFrame(rows)


def first_to_lose_formation(steps: pd.DataFrame, threshold: float = 0.5) -> pd.DataFrame:
    """Which UAV slot loses formation first: per episode, the UAV whose error |p - p_des| first exceeds
    ``threshold`` (m); ties at the same step go to the larger error. One row per (group, job, episode) with
    ``uav`` and ``step`` (episodes in which no UAV exceeds the threshold are left out)."""
    over = steps[steps["error"] > threshold]
    if over.empty:
        return pd.DataFrame(columns=["group", "job", "episode", "uav", "step", "error"])
    over = over.sort_values(["group", "job", "episode", "step", "error"], ascending=[True, True, True, True, False])
    return over.groupby(["group", "job", "episode"], as_index=False).first()[
        ["group", "job", "episode", "uav", "step", "error"]]


def steps_to_threshold(train: pd.DataFrame, threshold: float, window: int = 10,
                       by: tuple[str, ...] = ("arm", "seed", "stage")) -> pd.DataFrame:
    """Learner steps until the training success rate first reaches ``threshold``: per (``by``) group of
    ``train.jsonl`` rows, the running mean of ``success_rate`` over the last ``window`` iterations (iterations
    without a finished episode count as 0), and the ``learner_steps`` of the first iteration where it is at least
    ``threshold``; NaN where it never is. One row per group with ``steps`` and ``final`` (the mean of the last
    ``window`` iterations)."""
    if not 0 < threshold <= 1 or window < 1:
        raise ValueError(f"threshold must be in (0, 1] and window at least 1, got {threshold}, {window}")
    rows = []
    keys = [k for k in by if k in train.columns]
    for key, g in train.sort_values("learner_steps").groupby(keys, sort=True):
        success = g["success_rate"].astype(float).fillna(0.0).to_numpy()
        running = np.convolve(success, np.ones(window) / window)[: len(success)]
        hit = np.flatnonzero(running >= threshold)
        rows.append({**dict(zip(keys, key if isinstance(key, tuple) else (key,), strict=True)),
                     "steps": float(g["learner_steps"].to_numpy()[hit[0]]) if len(hit) else math.nan,
                     "final": float(success[-window:].mean())})
    return pd.DataFrame(rows)


def first_to_collide(steps: pd.DataFrame) -> pd.DataFrame:
    """Which UAV slot collides first: per episode of a rollouts table (``load_rollouts(...).steps``), the UAVs
    flagged ``collided`` at the first step where any is (several where they collide at the same step). One row
    per (episode, uav) with ``step``; episodes without a collision are left out."""
    hit = steps[steps["collided"].astype(bool)]
    if hit.empty:
        return pd.DataFrame(columns=["episode", "uav", "step"])
    first = hit.groupby("episode")["step"].transform("min")
    return hit[hit["step"] == first][["episode", "uav", "step"]].reset_index(drop=True)


def slots_near_trees(steps: pd.DataFrame, trees: dict[int, np.ndarray], tree_radius: float, uav_radius: float,
                     near: float = 0.2) -> dict:
    """How far UAVs fly from their formation slots near trees, and where the slot was when a UAV hit a tree.

    ``steps`` and ``trees`` are a rollouts table's (``load_rollouts(...)``); a UAV's clearance is its horizontal
    distance to a tree axis less both radii (m). Returns the median slot error |p - p_des| over all steps and over
    the steps where the UAV is within ``near`` m of a tree; and, at the first collision of each episode, for every
    UAV that collided within ``uav_radius`` of a tree surface: how many (``tree_hits``), the median clearance of
    its slot from that tree (``slot_clearance``), the share of those slots inside the collision distance
    (``slot_inside``: a slot that the UAV cannot hold without hitting the tree) and the median slot error over the
    10 steps before the hit (``error_before``)."""
    hits: dict[int, list[tuple[int, int]]] = {}
    for row in first_to_collide(steps).itertuples():
        hits.setdefault(row.episode, []).append((row.uav, row.step))
    errors, near_errors, slot_clear, before = [], [], [], []
    for episode, g in steps.groupby("episode"):
        axes = np.asarray(trees.get(episode, np.zeros((0, 2))), float).reshape(-1, 2)
        error = g["error"].to_numpy(float)
        errors.append(error)
        if not len(axes):
            continue
        uavs, times = g["uav"].to_numpy(), g["step"].to_numpy()
        clear = np.linalg.norm(g[["x", "y"]].to_numpy(float)[:, None] - axes[None], axis=-1) \
            - tree_radius - uav_radius  # (rows, trees)
        near_errors.append(error[clear.min(-1) < near])
        slots = g[["x_des", "y_des"]].to_numpy(float)
        for uav, step in hits.get(episode, []):
            at = np.flatnonzero((uavs == uav) & (times == step))[0]
            tree = int(clear[at].argmin())
            if clear[at, tree] > uav_radius:  # collided with a UAV or the ground, not near a tree
                continue
            slot_clear.append(float(np.linalg.norm(slots[at] - axes[tree]) - tree_radius - uav_radius))
            before.append(float(np.median(error[(uavs == uav) & (times >= step - 10) & (times <= step)])))

    def median(values) -> float:
        return float(np.median(values)) if len(values) else math.nan

    near_all = np.concatenate(near_errors) if near_errors else np.zeros(0)
    return {"error": median(np.concatenate(errors) if errors else []), "error_near_trees": median(near_all),
            "near_share": len(near_all) / max(1, sum(map(len, errors))), "tree_hits": len(slot_clear),
            "slot_clearance": median(slot_clear),
            "slot_inside": float(np.mean(np.array(slot_clear) < 0)) if slot_clear else math.nan,
            "error_before": median(before)}


def on_common_successes(a: pd.DataFrame, b: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """Path cost, stability and steps of two controllers on the episodes both succeeded in (paired by split,
    evaluation seed and episode), so that neither side's mean is taken over easier episodes than the other's.
    ``a`` and ``b`` are ``episodes.jsonl`` tables; one row per metric with both means, the paired difference
    a - b and its t interval, and the number of common successes."""
    both = pair_episodes(a, b, ("success", *MEANS))
    if both is None:
        raise ValueError("the two evaluations did not fly the same episodes")
    both = both[both["success_a"].astype(bool) & both["success_b"].astype(bool)]
    rows = []
    for metric in MEANS:
        diff, (lo, hi) = mean_ci((both[f"{metric}_a"] - both[f"{metric}_b"]).astype(float).to_numpy(), confidence)
        rows.append({"metric": metric, "a": float(both[f"{metric}_a"].mean()), "b": float(both[f"{metric}_b"].mean()),
                     "difference": diff, "lo": lo, "hi": hi, "episodes": len(both)})
    return pd.DataFrame(rows)


def trade(a: pd.DataFrame, b: pd.DataFrame, after_step: int = 0) -> dict:
    """What controller ``a`` does with base ``b``'s episodes (paired ``episodes.jsonl`` tables): of the episodes
    ``b`` completes, how many ``a`` keeps; of those it fails, how many ``a`` rescues. With ``after_step`` T, only
    the episodes ``b`` still flies after step T count (those that last over T steps, whatever their end);
    ``same_before`` then says whether ``a``'s rows equal ``b``'s on all the others (success, steps, collision),
    as they must for a controller that flies ``b`` alone up to T (``ppo.residual_from_step``)."""
    both = pair_episodes(a, b, ("success", "steps", "collision"))
    if both is None:
        raise ValueError("the two evaluations did not fly the same episodes")
    ok_a, ok_b = both["success_a"].astype(bool), both["success_b"].astype(bool)
    live = both["steps_b"] > after_step
    early = both[~live]
    same = all((early[f"{c}_a"] == early[f"{c}_b"]).all() for c in ("success", "steps", "collision"))
    return {"episodes": int(live.sum()), "base_successes": int((ok_b & live).sum()),
            "kept": int((ok_a & ok_b & live).sum()), "base_failures": int((~ok_b & live).sum()),
            "rescued": int((ok_a & ~ok_b & live).sum()), "same_before": bool(same)}
