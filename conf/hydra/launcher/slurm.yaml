# SLURM: each job of the sweep becomes one task of a SLURM job array, submitted by submitit (ours).
#   pip install -e '.[slurm]'; python runners/run.py -m hydra/launcher=slurm hydra.launcher.partition=cpu seed=0,1,2
# Extends the plugin's own `submitit_slurm` config (hydra-submitit-launcher); any of its keys can be overridden.
defaults:
  - submitit_slurm
  - _self_

# SLURM partition, name (null: the cluster's default partition)
partition: null
# wall-clock limit of one job, minutes (experiment=paper took about 10 min on 2 CPU cores)
timeout_min: 60
# CPU cores of one job, count
cpus_per_task: 2
# GPUs per node, count (0: the CPU simulator)
gpus_per_node: 0
# memory of one job, GB
mem_gb: 8
# jobs of the array running at once, count
array_parallelism: 32
