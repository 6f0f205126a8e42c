# A Ray cluster through hydra-ray-launcher (`make ray` installs it): one Ray task per job.
# Start a cluster (`ray start --head` here, or on a head node), then
#   python -m vlmplan -m hydra/launcher=ray_cluster hydra.launcher.ray.init.address=HOST:6379 \
#     tracking.uri=http://tracking-host:5000 cache.dir=/shared/vlmplan-cache ...
# Without an address (RAY_ADDRESS unset) `auto` finds a cluster started on this machine.
# `hydra/launcher=ray` (the plugin's own config) starts a private local instance instead.
defaults:
  - ray
  - _self_
ray:
  init:
    address: ${oc.env:RAY_ADDRESS,auto}
    # The plugin asks for a 75 MB object store, which ray.init refuses when it joins a cluster.
    object_store_memory: null
  remote:
    num_cpus: 1   # one job per CPU; trial_workers=N within a job are threads
