# python export.py run_dir=<train run dir> format=numba: a self-contained controller for a real-time loop.
defaults:
  - override hydra/job_logging: stdout  # no <job>.log file: the scripts print, they do not log
  - _self_

run_dir: null           # a train run dir (reads .hydra/config.yaml and checkpoints/)
format: numpy           # numpy (NumPy only, plain Python on lists) or numba (the same step, numba.njit-compiled)
controller: null        # fnn, ffnn_pid, pid or ffnn (null: the run's main controller)
out: null               # the export dir (null: outputs/export/<run dir name>-<controller>-<format>)
overwrite: false        # true: replace a previous export in out (only a dir holding a manifest.json)

hydra:
  output_subdir: null   # export.py writes no .hydra/ of its own: the export dir's manifest.json records the run
  run:
    dir: .              # and no Hydra run dir either
  job:
    chdir: false
