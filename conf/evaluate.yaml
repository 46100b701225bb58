# Evaluation of one controller on a fixed list of episodes (SPEC 10).
#   python runners/evaluate.py controller=apf eval.episodes=1000 eval.seed=S
defaults:
  - evaluate_schema
  - env: default
  - reward: paper
  - heuristic: paper
  - apf: tuned
  - eval: default
  - sim: cpu
  - _self_

# who flies every UAV: apf (the baseline), ppo (a trained run's policies, needs run=) or hover
controller: apf
# a finished training run dir (path): controller=ppo flies its policies, controller=apf its task and APF
# (the APF the run's own evaluation flew); null: the APF on this config's env
run: null
# more finished training run dirs of run's task (list of paths): with controller=ppo every UAV flies the mean of
# the mean actions of run's policy and theirs, an ensemble (ours; []: run's policies alone)
ensemble: []
# allow writing into a hydra.run.dir that already holds results (they are replaced) (ours)
overwrite: false

hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/evaluate/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
