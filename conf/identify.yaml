# python identify.py data=<log file or dir> robot=<built-in name | urdf robot.name=/path/arm.urdf>:
# identify the nominal model (inertials, armature, friction) from logs; the URDF is the prior.
defaults:
  - robot: two_link
  - plant: torque        # the actuator (mode, servo loop of eq. 9) and the friction law the logs were taken with
  - timing: default      # timing.train.control_dt: the period the logs must have (conf/timing/default.yaml)
  - override hydra/job_logging: stdout  # no <job>.log file: the scripts print, they do not log
  - _self_

data: ???               # measured logs: a .csv/.npz file or a directory of them (format: fnn_torch/learn/logs.py)
truth: null             # simulated logs only: the true arm (built-in name or URDF path) for a true-vs-identified table
num_threads: 1          # torch intra-op threads (null = torch's default)
logs:                   # how the logs are differentiated (Savitzky-Golay) and split; same keys as train.py's
  window: 101           # samples (odd): 202 ms at 2 ms sampling; q_ddot noise enters the regressor (errors in variables)
  order: 5              # polynomial degree, >= 2 (q_ddot) and < window; quintic: little bias from the wide window
  velocity: smoothed    # smoothed: qd from the differentiator; measured: the log's qd_<j> columns
  held_out: 0.2         # the last fraction of each run, kept out of the fit (the held-out RMSE)
  input_delay: 0.5      # samples: the logged input acts this much later (0.5 = zero-order hold; add the robot's latency)
  exclude_saturated: true  # drop samples where an actuator sat at its limit (the model does not hold there)
  resample: false       # a run at another period than timing.train.control_dt: refused (false), resampled linearly (true)
  mode: null            # torque or servo (what u is) for logs that declare none (CSV '# mode: servo'); null: the file says
identify:
  prior_std: 1.0        # the URDF prior's 1-sigma width, a fraction of each parameter's URDF value (scale)
  tolerance: 0.05       # identifiable: the data alone fix a parameter to this fraction of its scale (1 sigma)
  armature: true        # identify the armature G^2 J_m (false: keep the YAML's)
  adam_iterations: 0    # Adam warm-up steps of the physical refinement (0: L-BFGS from the least squares)
  lr: 0.001             # Adam learning rate
  lbfgs_iterations: 100 # L-BFGS iterations of the physical refinement (0: the least squares, projected)
  memory_budget_gb: null  # GiB the fit may plan to hold (its regressor, rows x joints x parameters); null: half the free memory

hydra:
  output_subdir: null   # identify.py writes .hydra/ itself, after its checks
  run:
    dir: outputs/identify/${robot_dir:${robot.name}}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
