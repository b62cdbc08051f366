# @package _global_
# The paper's experiment: joint 1 of the 6-axis arm driven alone (others locked), 30 deg 1 Hz sine.
defaults:
  - override /robot: puma560
  - override /scenario: experiment_sine
experiment_name: paper_experiment  # names the run dir
robot:
  active: [joint1]      # drive joint 1 only
  locked_at: 0.0        # rad, the other joints' position
controller:
  fngs: {error_scale: 0.2, rate_scale: 2.0}   # rad, rad/s: larger motions than the paper simulation
task:
  reference:            # the experiment's family: its scenarios are sines (with and without payload), no steps
    families: [sine]                        # (the general sines and steps left every trained controller lost)
    sine_amplitude: [0.1745329, 0.5235988]  # rad, 10 to 30 deg
    sine_frequency: [0.5, 1.0]              # Hz
trainer:
  truncate_every: null  # full BPTT over the 1 s rollouts, as the default: bounded here (|g| 0.05-0.45 at the initial weights, RK4 2 ms)
