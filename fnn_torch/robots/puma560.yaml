# PUMA 560 actuators (Corke & Armstrong-Helouvry 1994, Robotics Toolbox mdl_puma560).
# Joint-side values from the motor-side data: armature = G^2 Jm, viscous = G^2 B,
# coulomb = G * mean(|Tc+|, |Tc-|) (the model's asymmetric Tc made symmetric).
tool_link: tool
joints:
  joint1:
    gear_ratio: 62.6111        # G
    rotor_inertia: 0.0002     # J_m, kg m^2 (motor side); armature G^2 J_m = 0.78403
    motor_constant: 8.133      # K_tau, N m / V: torque_limit / 12 V (servo mode; not in the 1994 data)
    voltage_limit: 12.0      # V
    viscous: 5.80182          # N m s / rad, joint side (B = 0.00148 motor side)
    coulomb: 25.9836          # N m, joint side (Tc = 0.395, -0.435 motor side)
    torque_limit: 97.6     # N m
  joint2:
    gear_ratio: 107.815        # G
    rotor_inertia: 0.0002     # J_m, kg m^2 (motor side); armature G^2 J_m = 2.3248
    motor_constant: 15.53      # K_tau, N m / V: torque_limit / 12 V (servo mode; not in the 1994 data)
    voltage_limit: 12.0      # V
    viscous: 9.49687          # N m s / rad, joint side (B = 0.000817 motor side)
    coulomb: 10.6198          # N m, joint side (Tc = 0.126, -0.071 motor side)
    torque_limit: 186.4     # N m
  joint3:
    gear_ratio: 53.7063        # G
    rotor_inertia: 0.0002     # J_m, kg m^2 (motor side); armature G^2 J_m = 0.57687
    motor_constant: 7.45      # K_tau, N m / V: torque_limit / 12 V (servo mode; not in the 1994 data)
    voltage_limit: 12.0      # V
    viscous: 3.98043          # N m s / rad, joint side (B = 0.00138 motor side)
    coulomb: 6.3642          # N m, joint side (Tc = 0.132, -0.105 motor side)
    torque_limit: 89.4     # N m
  joint4:
    gear_ratio: 76.0364        # G
    rotor_inertia: 3.3e-05     # J_m, kg m^2 (motor side); armature G^2 J_m = 0.19079
    motor_constant: 2.017      # K_tau, N m / V: torque_limit / 12 V (servo mode; not in the 1994 data)
    voltage_limit: 12.0      # V
    viscous: 0.411645          # N m s / rad, joint side (B = 7.12e-05 motor side)
    coulomb: 1.06831          # N m, joint side (Tc = 0.0112, -0.0169 motor side)
    torque_limit: 24.2     # N m
  joint5:
    gear_ratio: 71.923        # G
    rotor_inertia: 3.3e-05     # J_m, kg m^2 (motor side); armature G^2 J_m = 0.17071
    motor_constant: 1.675      # K_tau, N m / V: torque_limit / 12 V (servo mode; not in the 1994 data)
    voltage_limit: 12.0      # V
    viscous: 0.427283          # N m s / rad, joint side (B = 8.26e-05 motor side)
    coulomb: 0.854445          # N m, joint side (Tc = 0.00926, -0.0145 motor side)
    torque_limit: 20.1     # N m
  joint6:
    gear_ratio: 76.686        # G
    rotor_inertia: 3.3e-05     # J_m, kg m^2 (motor side); armature G^2 J_m = 0.19406
    motor_constant: 1.775      # K_tau, N m / V: torque_limit / 12 V (servo mode; not in the 1994 data)
    voltage_limit: 12.0      # V
    viscous: 0.215823          # N m s / rad, joint side (B = 3.67e-05 motor side)
    coulomb: 0.55444          # N m, joint side (Tc = 0.00396, -0.0105 motor side)
    torque_limit: 21.3     # N m
