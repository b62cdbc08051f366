# Training data: references and plant randomization.
ffnn_samples: 8192      # stage 1 samples (r, r_dot, r_ddot) drawn from random smooth references
ffnn_reference: {kind: random_smooth, amplitude: 0.3, bandwidth: 1.5, n_components: 6}  # rad, Hz
horizon: 1.0            # s, stage 2 rollout length (truncated BPTT: trainer.truncate_every)
batch: 24               # references (and randomized plants) per stage-2 epoch: 12 of each family
reference:              # the scenario families, never the evaluation references (fnn_torch.sim.reference.scenario_mix)
  kind: scenario_mix                      # reference generator (fnn_torch.sim.reference.REFERENCES)
  families: [sine, step]                  # element b is of family b % 2 (random_smooth also allowed)
  sine_amplitude: [0.0174533, 0.5235988]  # rad, log-uniform: 1 deg (case 1) to 30 deg (the experiment)
  sine_frequency: [0.1, 1.0]              # Hz, uniform (case 1 is 0.16 Hz, the experiment 1 Hz)
  step_amplitude: [0.02, 0.5]             # rad, uniform size, random sign (case 3: 0.5 rad)
  step_start: [0.05, 0.3]                 # s
  step_smoothing: [0.2, 0.6]              # s, minimum-jerk blend of the smoothed steps (peak 4.7 rad/s at 0.5 rad)
  raw_step_fraction: 0.5                  # ideal steps (as case 3), the rest smoothed
  smooth_amplitude: 0.3                   # rad, peak of the random smooth references (family random_smooth)
  smooth_bandwidth: 1.0                   # Hz
  n_components: 4                         # sines per random smooth reference
val_batch: 12           # held-out validation references (same families, their own seeds): pick the best epoch
protocol: held_out      # held_out: train on the families above; paper: on the scenario's target trajectory (N = 50)
randomization:          # per batch element, uniform in [low, high]
  payload: [0.0, 1.0]         # kg at the tool
  friction_scale: [0.5, 2.0]  # multiplies every friction coefficient
  inertia_scale: [0.9, 1.1]   # multiplies every link mass and inertia
home: zero              # pose the references move about: zero (the paper) or mid_range of the URDF limits
