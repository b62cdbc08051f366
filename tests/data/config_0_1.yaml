robot:
  name: two_link
  locked: null
  active: null
  locked_at: 0.0
plant:
  mode: servo
  friction:
  - viscous
  - stribeck
  friction_eps: 0.02
  stribeck_velocity: 0.05
  servo:
    kp: 10.0
    ka: 1.2
    kv: 2.5
    voltage_limit: 12.0
  deadzone: 0.0
  backlash: 0.0
  sensor_noise: 0.0
  velocity_noise: 0.0
  quantization: 0.0
  payload: 0.0
  disturbance: null
  fd_method: aba
controller:
  name: fnn
  ffnn:
    hidden: 4
    activation: linear
    all_joints: false
    bias: true
    target: full
  fngs:
    error_scale: 0.1
    rate_scale: 0.5
    centers:
    - -1.0
    - 0.0
    - 1.0
    width: 0.6
    membership: gaussian
    use_table1: true
    integral_limit: 1.0
    gains:
      servo:
        kp: 2.0
        ki: 10.0
        kv: 0.1
      torque:
        kp: 400.0
        ki: 400.0
        kv: 40.0
    integral: incremental
    min_width: 0.25
    kv_max: auto
  decoupling: true
  nominal_bias: false
task:
  ffnn_samples: 8192
  ffnn_reference:
    kind: random_smooth
    amplitude: 0.3
    bandwidth: 1.5
    n_components: 6
  horizon: 1.0
  batch: 24
  reference:
    kind: scenario_mix
    families:
    - sine
    - step
    sine_amplitude:
    - 0.0174533
    - 0.5235988
    sine_frequency:
    - 0.1
    - 1.0
    step_amplitude:
    - 0.02
    - 0.5
    step_start:
    - 0.05
    - 0.3
    step_smoothing:
    - 0.2
    - 0.6
    raw_step_fraction: 0.5
    smooth_amplitude: 0.3
    smooth_bandwidth: 1.0
    n_components: 4
  randomization:
    payload:
    - 0.0
    - 1.0
    friction_scale:
    - 0.5
    - 2.0
    inertia_scale:
    - 0.9
    - 1.1
  home: zero
  protocol: held_out
  val_batch: 12
trainer:
  ffnn:
    iterations: 5000
    lr: 0.01
    batch_size: 256
  fngs:
    epochs: 50
    lr: 0.05
  pid:
    epochs: 50
    lr: 0.05
  clip: 1.0
  effort_weight: 0.0
  dt: 0.002
  control_dt: 0.002
  integrator: rk4
  truncate_every: null
  checkpoint_every: null
  save_every: 5
  val_every: 5
  histograms_every: 10
  figures_every: 25
  val_horizon: 1.0
  eval_horizon: 10.0
  eval_dt: 0.001
  eval_integrator: rk4
  stop_after: null
  progress: true
  compile: auto
  memory_budget_gb: 2.0
  loss: relative
  lr_schedule: cosine
  lr_final: 0.1
  select: best_val
  eval_check: true
scenario:
  name: case1_sine
  robot: two_link
  reference:
    kind: sine
    amplitude: 0.0174533
    omega: 1.0
    phase: 0.0
  horizon: 10.0
  payload: 0.0
  step: false
  coupling: false
  home: zero
  grid: null
baselines:
  pid:
    name: pid
    gains:
      servo:
        kp: 2.0
        ki: 10.0
        kd: 0.1
      torque:
        kp: 400.0
        ki: 400.0
        kd: 40.0
    integral_limit: 1.0
    kd_max: auto
  fgs_pid:
    name: fgs_pid
    gains:
      servo:
        kp_min: 2.0
        kp_max: 3.0
        kd_min: 0.08
        kd_max: 0.16
      torque:
        kp_min: 200.0
        kp_max: 400.0
        kd_min: 20.0
        kd_max: 40.0
    error_scale: 0.05
    rate_scale: 0.5
    defuzzification: singleton
    integral_limit: 1.0
    kd_max: auto
  ctc:
    name: ctc
    kp: 400.0
    ki: 0.0
    kv: null
  mrgs:
    name: mrgs
    kp: 400.0
    ki: 0.0
    kv: null
    gravity_compensation: true
num_threads: 1
seed: 0
device: cpu
dtype: float64
resume: false
overwrite: false
experiment_name: paper_simulation
data: null
logs:
  window: 81
  order: 4
  velocity: smoothed
  held_out: 0.2
  input_delay: 0.5
  exclude_saturated: true
