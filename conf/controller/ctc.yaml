# Computed torque on the nominal model (eq. 2-5), critical damping k_v = 2 sqrt(k_p).
name: ctc                   # controller type (fnn, pid, ctc, mrgs, ffnn_pid)
kp: 400.0               # 1/s^2 (closed-loop natural frequency 20 rad/s)
ki: 0.0                 # 1/s^3
kv: null                # 1/s; null = 2 sqrt(kp)
