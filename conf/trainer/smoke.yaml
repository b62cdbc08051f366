# @package _global_
# A seconds-long run for tests and CI: trainer/default with these keys changed (also shortens the task).
defaults:
  - default@trainer
trainer:
  ffnn: {iterations: 60, lr: 0.02, batch_size: 128}   # Adam steps, learning rate, samples per step
  fngs: {epochs: 4}       # epochs
  pid: {epochs: 3}        # epochs
  checkpoint_every: 25    # control steps per checkpointed segment
  compile: false          # eager: a smoke run is shorter than a compile
  save_every: 1           # epochs between last.pt writes
  val_every: 2            # epochs between validation rollouts
  histograms_every: 2     # epochs between histograms
  figures_every: 2        # epochs between figures
  val_horizon: 0.1        # s, horizon of the scenario curves
  eval_horizon: 0.2       # s, final evaluation horizon
  progress: false         # tqdm progress bars
timing:
  eval: {dt: 0.002}       # s, evaluation integration step (the control period: one step per interval)
task:
  horizon: 0.1           # s, stage 2 rollout length
  batch: 2               # references per epoch
  val_batch: 2           # held-out validation references
  ffnn_samples: 512      # stage 1 samples
