# vlmplan: one Hydra job = one scenario (task x model) and planner; -m sweeps them.
defaults:
  - vlmplan_schema
  - _self_
  - env: cube_easy
  - model: oracle
  - planner: cl_short
  - horizon: null     # horizon=full|half|short overrides the planner preset
  - warm_start: null  # warm_start=on|off likewise
  - override hydra/job_logging: vlmplan
  - override hydra/launcher: parallel  # a sweep's jobs in parallel processes (vlmplan/lanes.py)

# Every other key and its default is in the schema, vlmplan/config.py (written once, there):
# trials, trial_workers, rerun, max_plan_actions, env_file, tracking.*, resume.*, cache.*,
# render.*, motion.*, metrics.*, record.*, plugins. Set any on the command line.

# Default folders are the process's own (its id after the time; a sweep's jobs are named by the
# model's label, so two models never share one); a folder you set is used as given, and a second
# live job that finds it in use writes into a fresh folder inside it (vlmplan/jobdir.py).
hydra:
  run:
    dir: multirun/single/${now:%Y-%m-%d}/${now:%H-%M-%S}_${vlmplan.pid:}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_${vlmplan.pid:}
    subdir: ${hydra.job.num}_${env.id}_${vlmplan.model_dir:}_${planner.id}
  job:
    chdir: false
