# The proposed controller (Fig. 1/2): FF-NN feed-forward + FN-GS feedback, decoupled by M_hat(q) in torque mode.
name: fnn                   # controller type (fnn, pid, ctc, mrgs, ffnn_pid)
ffnn:
  hidden: 4             # hidden units of each joint's 3-4-1 network
  activation: linear    # linear (eq. 12-13) or tanh
  all_joints: false     # true: every joint's net sees x1 = [q_d, qd_d, qdd_d] of all joints (eq. 8)
  bias: true            # output bias (an extension: carries gravity at the working point); false = the paper's net
  target: full          # FF-NN target in torque mode: full torque or eq6 (gravity, Coulomb excluded)
fngs:
  error_scale: 0.1      # rad, e_p at which a membership function reads "big"
  rate_scale: 0.5       # rad/s, same for e_v
  centers: [-1.0, 0.0, 1.0]  # NB, S, PB centres in scaled units
  width: 0.6            # Gaussian sigma in scaled units
  membership: gaussian  # gaussian, bell or triangular
  use_table1: true      # Table 1 rule masks (PID centre, PD edges, P corners)
  integral_limit: 1.0   # rad s, anti-windup clamp of the integral of e_p (incremental: of z, at this x max rule k_I)
  integral: incremental # incremental: z = int K_i e_p dt (no hidden derivative gain); positional: K_i int e_p (eq. 22)
  kv_max: auto          # bound on every rule's k_v (s servo, 1/s torque); auto: half the 2 ms ZOH loop's flip limit; null: none
  min_width: 0.25       # floor of the membership widths (scaled units): bounds how fast a gain can change with e
  gains:                # initial k = w^2 of every rule, per plant mode
    servo: {kp: 2.0, ki: 10.0, kv: 0.1}         # u_FN in rad: (rad/rad, 1/s, s)
    torque: {kp: 400.0, ki: 400.0, kv: 40.0}    # u_FN in rad/s^2 (scaled by M_hat): (1/s^2, 1/s^3, 1/s)
decoupling: true        # torque mode: tau = FFNN + M_hat(q) u_FN (eq. 2); false: tau = FFNN + u_FN
nominal_bias: false     # torque mode: also add the nominal C q_dot + G
