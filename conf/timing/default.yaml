# The sampled loop's timing (fnn_torch.sim.timing.Timing): integration step, control period (ZOH), integrator.
train:                  # the training rollouts (stage 2, the tuned baselines, validation)
  dt: 0.002             # s, integration step (RK4 at 2 ms is converged: docs "Numerics")
  control_dt: 0.002     # s, control period (ZOH): every controller integrates with it, references are sampled at it
  integrator: rk4       # rk4, semi_implicit or euler (semi-implicit at 2 ms flips on the servo's fast mode)
eval:                   # the evaluation table (train.py's last stage; evaluate.py's dt=/integrator= override it)
  dt: 0.001             # s, integration step
  control_dt: ${..train.control_dt}  # s, control period: the training one (the controllers run at one period)
  integrator: rk4       # rk4, semi_implicit or euler (semi-implicit at 1 ms flips for derivative gains above ~0.25 s)
  check: true           # rerun at 2 x dt and flag a headline metric that moves by more than 1 %
