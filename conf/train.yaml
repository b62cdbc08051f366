# python train.py: offline training of the proposed controller and the tuned PID baseline.
defaults:
  - robot: two_link
  - plant: paper_table2
  - controller: fnn
  - task: default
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
experiment_name: paper_simulation  # set by the experiment file; names the run dir

hydra:
  output_subdir: null   # train.py writes .hydra/ itself, after the run dir's checks
  run:
    dir: outputs/train/${robot_dir:${robot.name}}-${experiment_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: outputs/train/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${robot_dir:${robot.name}}-seed${seed}
  job:
    chdir: false
