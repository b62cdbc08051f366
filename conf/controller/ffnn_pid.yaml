# Ablation: the trained FF-NN + a fixed-gain PID (tuned like the PID baseline).
name: ffnn_pid              # controller type (fnn, pid, ctc, mrgs, ffnn_pid)
ffnn:
  hidden: 4             # hidden units per joint
  activation: linear    # linear or tanh
  all_joints: false     # eq. 8 inputs of all joints
  bias: true            # output bias (an extension: carries gravity at the working point); false = the paper's net
  target: full          # torque-mode target: full or eq6
gains: ${baselines.pid.gains}  # initial PID gains, as the PID baseline
integral_limit: 1.0     # rad s
decoupling: true        # torque mode: PID output scaled by M_hat(q)
kd_max: ${baselines.pid.kd_max}  # cap of k_d, as the PID baseline
