# SLURM through hydra-submitit-launcher: one array task per job. Point every job at one
# tracking server and one shared cache (docs/sweeps.md), e.g.
#   python -m vlmplan -m hydra/launcher=slurm hydra.launcher.partition=gpu \
#     tracking.uri=http://tracking-host:5000 cache.dir=/shared/vlmplan-cache ...
defaults:
  - submitit_slurm
  - _self_
timeout_min: 240
cpus_per_task: 2
mem_gb: 8
tasks_per_node: 1
nodes: 1
array_parallelism: 64
