# The FF-NN alone (Fig. 10): stage 1 only, no feedback; u = u_FF (servo: a position command, torque: a torque).
name: ffnn              # controller type (fnn, pid, fgs_pid, ctc, mrgs, ffnn_pid, ffnn)
ffnn:
  hidden: 4             # hidden units of each joint's 3-4-1 network
  activation: linear    # linear (eq. 12-13) or tanh
  all_joints: false     # true: every joint's net sees x1 = [q_d, qd_d, qdd_d] of all joints (eq. 8)
  bias: true            # output bias (an extension: carries gravity at the working point); false = the paper's net
  target: full          # FF-NN target in torque mode: full torque or eq6 (gravity, Coulomb excluded)
