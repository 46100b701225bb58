# A running Ray cluster (`ray start --head` on one node, `ray start --address=HEAD:6379` on the others):
# every job of the sweep becomes a Ray task anywhere on the cluster (ours).
#   pip install -e '.[ray]'; python runners/run.py -m hydra/launcher=ray_cluster experiment=paper,no_heuristic seed=0,1,2
# Every node needs this project installed at the same path, and the sweep dir on a shared file system.
defaults:
  - ray
  - _self_

ray:
  # keyword arguments of ray.init()
  init:
    # connect to the cluster this node belongs to (RAY_ADDRESS or the local head), never start one
    address: auto
  # options of ray.remote() for each job
  remote:
    # CPUs one job reserves, count (a chain trains on one core well; 2 with the compiled step)
    num_cpus: 2
    # GPUs one job reserves, count (0: the CPU simulator; 1 with sim=cuda)
    num_gpus: 0
