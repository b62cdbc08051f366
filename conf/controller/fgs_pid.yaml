# Fuzzy gain scheduling of PID (Zhao, Tomizuka & Isaka, IEEE Trans. SMC 1993), fnn_torch.control.fuzzy_pid:
# 49 rules on e and e_dot schedule K_p in [kp_min, kp_max], K_d in [kd_min, kd_max] and alpha in [2, 5],
# K_i = K_p^2 / (alpha K_d). The ranges and e_M, e_dot_M are learnable (w^2), tuned like the PID baseline.
name: fgs_pid               # controller type (fnn, pid, ctc, mrgs, ffnn_pid, fgs_pid)
gains:                      # initial gain ranges, per plant mode
  servo: {kp_min: 2.0, kp_max: 3.0, kd_min: 0.08, kd_max: 0.16}       # u = q_d + PID(e), a position command: rad/rad, s (K_d below the cap 0.174)
  torque: {kp_min: 200.0, kp_max: 400.0, kd_min: 20.0, kd_max: 40.0}  # 1/s^2, 1/s; times the nominal M_ii(0) (kg m^2)
error_scale: 0.05       # rad, e_M: |e| at which e is NB/PB (memberships saturate beyond)
rate_scale: 0.5         # rad/s, e_dot_M: same for e_dot = qd_d - qd (the paper's first difference is e_dot dt)
defuzzification: singleton  # singleton (Small = 0, Big = 1) or paper (logarithmic Small/Big output sets)
integral_limit: 0.03    # rad s, anti-windup clamp of the integral of e (incremental: of z, at this x the weakest K_i; docs "Baselines")
integral: incremental   # incremental: z = int K_i e dt (bumpless); positional: K_i int e (the paper's law, loses the step)
kd_max: auto            # cap of K_d (both ends of its range); auto: half the 2 ms ZOH loop's flip limit (as the FN-GS's k_v)
