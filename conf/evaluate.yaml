# python evaluate.py run_dir=<train run dir>: reload checkpoints, run the paper scenarios.
defaults:
  - scenario: case1_sine
  - override hydra/job_logging: stdout  # no <job>.log file: the scripts print, they do not log
  - _self_

run_dir: null           # a train run dir (reads .hydra/config.yaml and checkpoints/)
checkpoint: null        # or one checkpoint file (e.g. <run>/checkpoints/fngs.pt); its run's config is used
runs: null              # or several runs of one experiment: a sweep dir (train.py -m) or [dirA,dirB,..]
num_threads: 1          # torch intra-op threads (small-batch rollouts run fastest on one; null = torch's default)
device: cpu             # torch device: cpu or cuda
dtype: float64          # float32 or float64
horizon: null           # s, overrides every scenario's horizon (null: the scenario's own)
dt: null                # s, integration step (null: the run's timing.eval.dt)
integrator: null        # semi_implicit, rk4 or euler (null: the run's timing.eval.integrator)
compile: null           # torch.compile the closed loop: true, false, auto (null: the run's trainer.compile)
check_convergence: null # rerun every controller at 2 dt (or dt/2) and flag a headline metric that moves > 1 % (null: the run's timing.eval.check)
overwrite: false        # true: write into an output dir that already holds an evaluation (it is replaced)
dry_run: false          # true: print what the evaluation would run and its estimated time, then stop (writes nothing)
progress: true          # a progress bar over the scenarios, with the estimate printed before it starts
jobs: 1                 # runs= evaluated in this many processes at once (after the first, which fills the cache)
cache_dir: outputs/cache/optimal  # optimal rows kept by fingerprint (plant, reference, numerics) and reused (null: none)
optimal:                # the optimal row (best open-loop input on the exact plant, fnn_torch.eval.optimal); null: none
  max_iterations: 30    # Gauss-Newton iterations at most
  tolerance: 0.001      # stop when the mean relative loss improvement over 3 iterations is below this

hydra:
  output_subdir: null   # evaluate.py writes .hydra/ itself, after its checks
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
