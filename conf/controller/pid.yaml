# Fixed-gain independent-joint PID; its gains k = w^2 are tuned with the FN-GS's optimizer, loss and budget.
name: pid                   # controller type (fnn, pid, ctc, mrgs, ffnn_pid)
gains:
  servo: {kp: 2.0, ki: 10.0, kd: 0.1}         # position command u = q_d + PID(e): (rad/rad, 1/s, s)
  torque: {kp: 400.0, ki: 400.0, kd: 40.0}    # 1/s^2, 1/s^3, 1/s; multiplied by the nominal M_ii(0) (kg m^2)
integral_limit: 1.0     # rad s, anti-windup clamp
kd_max: auto            # cap of k_d (s servo, N m s/rad torque); auto: half the 2 ms ZOH loop's flip limit (as the FN-GS's k_v); null: none
