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
# # Training of the chain
#
# From each training job's `train.jsonl` (one row per PPO iteration): the mean reward per finished training
# episode and each of its terms (R_obs, R_pc, R_fc, R_vs), the success rate and the episode length, per
# stage over learner steps, and the chain's stages side by side for every arm. All logic lives in
# `analysis/` (tested); this is a view. Set `RUN_DIR` (or `FORMATION_RUN_DIR`) to a run or multirun dir, or
# run it headless: `python -m analysis.notebooks training DIR` (writes the executed .ipynb).

# %%
import os

from IPython.display import display

from analysis import figures
from analysis.load import load

# %% tags=["parameters"]
RUN_DIR = os.environ.get("FORMATION_RUN_DIR", "outputs/run")  # a training run dir or a multirun dir of them

# %%
study = load(RUN_DIR)
train = study.train
jobs = train["job"].nunique() if len(train) else 0
print(f"{len(train)} PPO iterations from {jobs} training jobs; arms {study.arms}")

# %% [markdown]
# ## Reward, success rate and episode length per stage

# %%
for arm in study.arms:
    if len(train) and (train["arm"] == arm).any():
        _ = figures.training_curves(train, arm)

# %% [markdown]
# ## Each reward term

# %%
for arm in study.arms:
    if len(train) and (train["arm"] == arm).any():
        _ = figures.reward_terms(train, arm)

# %% [markdown]
# ## The chain's stages side by side

# %%
if len(train):
    _ = figures.chain_stages(train, "mean_reward")
    _ = figures.chain_stages(train, "success_rate")

# %%
if len(train):
    last = train.sort_values("iteration").groupby(["arm", "seed", "stage"]).last()
    display(last[["stage_label", "learner_steps", "mean_reward", "success_rate", "episode_length"]])
