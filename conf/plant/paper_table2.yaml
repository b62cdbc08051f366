# The paper's simulation plant (Table 2): servo mode, K_p = 10, K_a = 1.2, K_v = 2.5, V_c = 12 V,
# Stribeck friction with F_c, F_s and C_q from the robot's actuator YAML. Table 2's dead zone
# (D_z = 10 deg), backlash (D_d = 2 deg) and noise (0.05 rad) are larger than the 1 deg reference
# of case 1; they are off here and can be turned on: plant.deadzone=0.1745 plant.backlash=0.0349 plant.sensor_noise=0.05
mode: servo             # u is a position command (rad)
friction: [viscous, stribeck]  # C_q q_dot + (F_c + (F_s - F_c) exp(-(q_dot/v_s)^2)) sign(q_dot)
friction_eps: 0.02      # rad/s, smooth-sign width
stribeck_velocity: 0.05 # rad/s, v_s
servo: {kp: 10.0, ka: 1.2, kv: 2.5, voltage_limit: 12.0}  # Table 2
deadzone: 0.0           # rad (Table 2 D_z = 0.1745 rad when turned on)
backlash: 0.0           # rad (Table 2 D_d = 0.0349 rad when turned on)
sensor_noise: 0.0       # rad (Table 2 "Nois" = 0.05 when turned on)
velocity_noise: 0.0     # rad/s
quantization: 0.0       # rad
payload: 0.0            # kg at the tool
disturbance: null       # torque disturbance generator, see plant/torque.yaml
fd_method: aba          # aba or crba
