# A training run: the chain (or a simultaneous baseline), then the final evaluation against the APF.
#   python runners/run.py reward.beta=0.05 chain.rounds=3
defaults:
  - run_schema
  - env: default
  - reward: paper
  - heuristic: paper
  - apf: tuned
  # the imitation's teacher (ours): null = the apf above; apf@expert=geodesic is the planner that knows the forest
  - apf@expert: null
  - eval: default
  - sim: cpu
  - chain: paper
  - ppo: paper
  - _self_
  - experiment: null

# seeds everything: network initialisation, PPO sampling and the training episodes (ours)
seed: 0
# continue the run in hydra.run.dir from its last finished stage or checkpoint
resume: false
# allow starting afresh in a dir that already holds a run
overwrite: false
# evaluate the final policies against the APF on the same evaluation episodes
final_eval: true

sim:
  # training compiles the step (auto: falls back to eager with a warning); evaluations stay eager unless on
  compile: auto

hydra:
  run:
    dir: outputs/run/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/run/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
