# @package _global_
# A seconds-long run for tests and CI (also shortens the task).
trainer:
  ffnn: {iterations: 60, lr: 0.02, batch_size: 128}   # Adam steps, learning rate, samples per step
  fngs: {epochs: 4, lr: 0.05}                          # epochs, learning rate
  pid: {epochs: 3, lr: 0.05}                           # epochs, learning rate
  clip: 1.0               # gradient-norm clip
  effort_weight: 0.0      # loss weight of mean u_fb^2
  dt: 0.002               # s, integration step
  control_dt: 0.002       # s, control period
  integrator: semi_implicit  # training integrator
  truncate_every: null    # control steps between detaches
  checkpoint_every: 25    # control steps per checkpointed segment
  memory_budget_gb: 2.0   # GiB bound on a stage-2 backward
  compile: false          # eager: a smoke run is shorter than a compile
  save_every: 1           # epochs between last.pt writes
  val_every: 2            # epochs between validation rollouts
  histograms_every: 2     # epochs between histograms
  figures_every: 2        # epochs between figures
  val_horizon: 0.1        # s, validation horizon
  eval_horizon: 0.2       # s, final evaluation horizon
  eval_dt: 0.002          # s
  eval_integrator: semi_implicit  # final evaluation integrator
  stop_after: null        # stop after this many stage-2 epochs (testing resume)
  progress: false         # tqdm progress bars
task:
  horizon: 0.1           # s, stage 2 rollout length
  batch: 2               # references per epoch
  ffnn_samples: 512      # stage 1 samples
