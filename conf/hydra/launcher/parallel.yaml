# The default launcher of a sweep (-m): its jobs in parallel processes through
# hydra-joblib-launcher, one per usable core and at most one per 3 GiB of memory
# (${vlmplan.jobs:}, vlmplan/lanes.py). Under trial_workers=auto the jobs running at once share
# model.max_concurrency. hydra.launcher.n_jobs=N sets the count; hydra/launcher=basic runs the
# jobs one after another in this process.
defaults:
  - joblib
  - _self_
n_jobs: ${vlmplan.jobs:}
