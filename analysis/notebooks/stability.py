# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Formation stability score
#
# The stability score of UAV *i* at a step is `1 / (1 + |p_i - p_des,i|)` (SPEC 10: 1 in its formation slot,
# 0.5 at 1 m from it); an episode's score is its mean over UAVs and steps. This notebook shows, for a run or a
# sweep: the score over time per UAV and per arm, its distribution per episode for PPO against the APF, how
# it drops near dense trees, and which UAV slots lose formation first. The per-step views need the
# evaluations' rollout recordings (`rollouts.mcap`). All logic lives in `analysis/` (tested); this is a view.
#
# Run it headless on a dir: `python -m analysis.notebooks stability DIR` (writes the executed .ipynb), or open
# it in Jupyter (jupytext opens the .py as a notebook) and set `RUN_DIR` below.

# %%
import os

from IPython.display import display

from analysis import figures, stats
from analysis.load import load

# %% tags=["parameters"]
RUN_DIR = os.environ.get("FORMATION_RUN_DIR", "outputs/run")  # a run dir, an evaluation dir or a multirun dir
MAX_EPISODES = int(os.environ.get("FORMATION_MAX_EPISODES", "50"))  # recorded episodes read per evaluation
THRESHOLD = 0.5  # m from its slot at which a UAV counts as out of formation

# %%
study = load(RUN_DIR)
print(f"{len(study.jobs)} jobs, arms: {study.arms}; groups: {study.groups}")
study.metrics[["job", "arm", "seed", "group", "episodes", "success_rate", "stability_mean", "stability_all_mean"]]

# %% [markdown]
# ## Stability per episode: PPO against the APF
# Every evaluation episode (blue) and the successful ones (orange); from `episodes.jsonl`.

# %%
_ = figures.stability_distribution(study.unique_episodes())

# %%
study.unique_episodes().groupby("group")["stability"].describe()

# %% [markdown]
# ## Over time, per UAV and per arm (from the recordings)

# %%
steps = study.rollouts(max_episodes=MAX_EPISODES)
print(f"{len(steps)} UAV-steps from {steps.groupby(['job', 'controller', 'episode']).ngroups} recorded episodes")
if steps.empty:
    print("no rollouts.mcap in these evaluations: the per-step views below are empty")

# %%
if not steps.empty:
    _ = figures.stability_over_time(steps)

# %% [markdown]
# ## Near dense trees
# Stability per UAV-step against the number of trees within 1.5 m (the sensing radius) of the UAV.

# %%
if not steps.empty:
    display(stats.stability_by_trees(steps))
    _ = figures.stability_vs_trees(steps)

# %% [markdown]
# ## Which slots lose formation first
# Per episode, the UAV that is first more than `THRESHOLD` m from its slot.

# %%
if not steps.empty:
    first = stats.first_to_lose_formation(steps, THRESHOLD)
    display(first.groupby(["group", "uav"]).size().rename("episodes").reset_index())
    _ = figures.first_to_lose(steps, THRESHOLD)
