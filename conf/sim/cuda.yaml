# The simulator on the first GPU.
defaults:
  - sim_schema
  - _self_

# torch device of every tensor
device: cuda
# torch.compile the step: auto | on | off
compile: auto
# torch intra-op threads, count; 0 keeps torch's default
threads: 0
# glibc malloc keeps freed memory for reuse: fewer page faults, a resident size at the run's peak, bool (ours)
retain_memory: true
