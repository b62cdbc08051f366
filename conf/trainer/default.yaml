ffnn:
  iterations: 5000      # stage 1 Adam steps (paper: N = 5000)
  lr: 0.01              # Adam learning rate
  batch_size: 256       # samples per step
fngs:
  epochs: 50            # stage 2 epochs (paper: N = 50), one batched rollout each
  lr: 0.05              # Adam learning rate on the FN-GS weights
pid:
  epochs: 50            # PID baseline: same budget as the FN-GS
  lr: 0.05              # same optimizer settings
clip: 1.0               # gradient-norm clip
effort_weight: 0.0      # weight of mean u_fb^2 in the loss
truncate_every: null    # control steps between detaches (truncated BPTT), null = full BPTT over the whole horizon
checkpoint_every: null  # control steps per gradient-checkpointing segment, null = chosen from memory_budget_gb
memory_budget_gb: 2.0   # GiB, bound on a stage-2 backward: picks checkpoint_every when it is null (null = no bound)
compile: auto           # torch.compile the closed loop: true, false or auto (CUDA, or CPU stages of >= 50k control steps)
save_every: 5           # epochs between last.pt writes
val_every: 5            # epochs between validation rollouts (held-out set, picks the best epoch)
histograms_every: 10    # epochs between TensorBoard histograms
figures_every: 25       # epochs between TensorBoard figures
val_horizon: 1.0        # s, horizon of the scenario-reference curves (scenario/*: for watching, never selection)
eval_horizon: 10.0      # s, horizon of the final evaluation table
loss: relative          # absolute: eq. 28 as printed; relative: each reference's error over its own size
lr_schedule: cosine     # constant or cosine (from lr down to lr_final x lr at the last epoch)
lr_final: 0.1           # fraction of the learning rate at the last epoch (cosine)
select: best_val        # keep the epoch best on the held-out validation set (best_val) or the last one
stop_after: null        # testing aid: stop (as if killed) after this many stage-2 epochs in total
progress: true          # tqdm progress bars
