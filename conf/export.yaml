# python export.py run_dir=<train run dir> format=numba: a self-contained controller for a real-time loop.
defaults:
  - controller: null    # controller=fnn|ffnn_pid|pid|fgs_pid|ffnn: which of the run's controllers (null: its main one);
                        # only the name of conf/controller/<name>.yaml is read, the run's checkpoints hold the rest
  - override hydra/job_logging: stdout  # no <job>.log file: the scripts print, they do not log
  - _self_

run_dir: null           # a train run dir (reads .hydra/config.yaml and checkpoints/)
format: numpy           # numpy (NumPy only, plain Python on lists) or numba (the same step, numba.njit-compiled)
out: null               # the export dir (null: outputs/export/<run dir name>-<controller>-<format>)
overwrite: false        # true: replace a previous export in out (only an export dir: its manifest.json, no other files)
allow_unfinished: false # true: export a run that did not finish (no last.pt, or stage not done); the manifest says so

hydra:
  output_subdir: null   # export.py writes no .hydra/ of its own: the export dir's manifest.json records the run
  run:
    dir: .              # and no Hydra run dir either
  job:
    chdir: false
