# one_link actuator: Table 2 servo. With K_tau = 0.8 N m / V the inner loop of eq. 9 has
# k_p = K_tau Ka Kp = 9.6 N m / rad and k_v = K_tau Ka Kv = 2.4 N m s / rad, so
# zeta = k_v / (2 sqrt(J k_p)) = 1.003: near critical damping, as the paper states.
tool_link: tool
joints:
  joint1:
    gear_ratio: 1.0        # G
    rotor_inertia: 0.0     # J_m, kg m^2 (J of Table 2 is the link inertia)
    motor_constant: 0.8    # K_tau, N m / V
    viscous: 1.5e-3        # N m s / rad (Table 2 C_q)
    coulomb: 1.96e-2       # N m (Table 2 F_c)
    static: 3.0e-2         # N m (Table 2 F_s)
    torque_limit: 9.6      # N m (= K_tau V_c)
    voltage_limit: 12.0    # V (Table 2 V_c)
