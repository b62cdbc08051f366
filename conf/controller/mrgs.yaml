# Model-referenced gain scheduling: PID gains follow M_hat_ii(q) to stay critically damped.
name: mrgs                  # controller type (fnn, pid, ctc, mrgs, ffnn_pid)
kp: 400.0               # 1/s^2
ki: 0.0                 # 1/s^3
kv: null                # 1/s; null = 2 sqrt(kp)
gravity_compensation: true  # torque mode: add the nominal G(q)
