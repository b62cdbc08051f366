# python train.py: offline training of the proposed controller and the tuned PID baseline.
defaults:
  - robot: two_link
  - plant: paper_table2
  - controller: fnn
  - task: default
  - timing: default           # integration step, control period, integrator (training, evaluation)
  - trainer: default
  - scenario: case1_sine
  - controller@baselines.pid: pid      # the PID baseline (tuned), the fuzzy gain-scheduled PID (tuned), CTC, MRGS
  - controller@baselines.fgs_pid: fgs_pid
  - controller@baselines.ctc: ctc
  - controller@baselines.mrgs: mrgs
  - _self_
  - experiment: paper_simulation   # after _self_, so an experiment file can override any key above
  - override hydra/job_logging: stdout  # no <job>.log file: the scripts print, they do not log

num_threads: 1          # torch intra-op threads (small-batch rollouts run fastest on one; null = torch's default)
seed: 0                 # master seed (references, randomization, initial weights)
device: cpu             # torch device: cpu or cuda
dtype: float64          # float32 or float64
resume: false           # continue the run dir (give it: hydra.run.dir=<run>) from checkpoints/last.pt
overwrite: false        # true: a fresh run may replace a run already in hydra.run.dir (its outputs are deleted)
restart_at: null        # with resume=true: run this stage and those after it again (pid, fgs_pid or eval); its baselines.<name> may differ from the run's
experiment_name: paper_simulation  # set by the experiment file; names the run dir
data: null              # measured logs for stage 1: a .csv/.npz file or a directory of them (format: fnn_torch/learn/logs.py); null = the model
logs:                   # how the logs are differentiated (Savitzky-Golay) and split
  window: 81            # samples (odd): 162 ms at 2 ms sampling (README "Learning from logs": 31 samples bias eq. 10's J/k_p by 5 % at 0.05 deg noise)
  order: 4              # polynomial degree, >= 2 (q_ddot) and < window
  velocity: smoothed    # smoothed: qd from the differentiator; measured: the log's qd_<j> columns
  held_out: 0.2         # the last fraction of each run, kept out of the fit (the held-out RMSE)
  input_delay: 0.5      # samples: the logged input acts this much later (0.5 = zero-order hold; add the robot's latency)
  exclude_saturated: true  # drop samples where the actuator sat at its limit (no inverse model there)
  resample: false       # a run at another period than timing.train.control_dt: refused (false), resampled linearly (true)
  mode: null            # torque or servo (what u is) for logs that declare none (CSV '# mode: servo'); null: the file says

hydra:
  output_subdir: null   # train.py writes .hydra/ itself, after the run dir's checks
  run:
    dir: outputs/train/${robot_dir:${robot.name}}-${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/train/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${robot_dir:${robot.name}}-seed${seed}
  job:
    chdir: false
