mode: torque            # u is a joint torque command (N m), saturated at the YAML torque_limit
friction: [viscous, coulomb]  # models from fnn_torch.model.friction.FRICTION_MODELS
friction_eps: 0.02      # rad/s, smooth-sign width of Coulomb friction
stribeck_velocity: 0.05 # rad/s, decay velocity of static friction
servo: {kp: 10.0, ka: 1.2, kv: 2.5, voltage_limit: 12.0}  # unused in torque mode
deadzone: 0.0           # N m, torque dead zone (0 = off)
backlash: 0.0           # rad, encoder-to-link play (0 = off)
sensor_noise: 0.0       # rad, std of position noise
velocity_noise: 0.0     # rad/s, std of velocity noise
quantization: 0.0       # rad, encoder resolution (0 = ideal)
payload: 0.0            # kg, point mass at the tool of the true arm
disturbance: null       # {kind: step|sinusoid|band_limited_noise, params: {...}} torque T_d (N m)
fd_method: aba          # forward dynamics: aba or crba
