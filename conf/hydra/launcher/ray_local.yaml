# Ray on this machine: the sweep starts a local Ray instance and runs each job as a Ray task (ours).
#   pip install -e '.[ray]'; python runners/run.py -m hydra/launcher=ray_local seed=0,1,2
# Extends the plugin's own `ray` launcher config (hydra-ray-launcher).
defaults:
  - ray
  - _self_

ray:
  # keyword arguments of ray.init()
  init:
    # no address: start a Ray instance for this sweep, stopped when it ends
    address: null
    # CPUs this Ray instance may use, count (ours: the 2 of the development machine)
    num_cpus: 2
    # the dashboard needs extra packages and a port; not needed for a sweep
    include_dashboard: false
  # options of ray.remote() for each job
  remote:
    # CPUs one job reserves, count: jobs at once = init.num_cpus / this
    num_cpus: 1
