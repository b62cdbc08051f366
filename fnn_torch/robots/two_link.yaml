# two_link actuators: direct-drive joints (no gear, no rotor inertia), ideal torque source.
# Servo mode (eq. 9) drives each joint with V = sat(Ka (Kp (u - q) - Kv qd), +-Vc), tau = K_tau V.
tool_link: tool
joints:
  joint1:
    gear_ratio: 1.0        # G
    rotor_inertia: 0.0     # J_m, kg m^2
    motor_constant: 5.0    # K_tau, N m / V
    viscous: 1.5e-3        # N m s / rad (Table 2 C_q)
    coulomb: 1.96e-2       # N m (Table 2 F_c)
    static: 3.0e-2         # N m (Table 2 F_s)
    torque_limit: 30.0     # N m
    voltage_limit: 12.0    # V (Table 2 V_c)
  joint2:
    gear_ratio: 1.0
    rotor_inertia: 0.0
    motor_constant: 5.0
    viscous: 1.5e-3
    coulomb: 1.96e-2
    static: 3.0e-2
    torque_limit: 30.0
    voltage_limit: 12.0
