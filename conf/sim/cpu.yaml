# Where and how the simulator runs.
defaults:
  - sim_schema
  - _self_

# torch device of every tensor: cpu | cuda | cuda:N
device: cpu
# torch.compile the step: auto (compile, fall back to eager with a warning) | on | off (eager)
compile: "off"
# torch intra-op threads, count; 0 keeps torch's default
threads: 0
# glibc malloc keeps freed memory for reuse: fewer page faults, a resident size at the run's peak, bool (ours)
retain_memory: true
