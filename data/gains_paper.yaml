# Table II of Sakaino 2021: gains of the robot controller.
kp: [9, 16, 16, 4, 9, 16]        # position feedback gain K_p (1/s^2)
kd: [6, 8, 8, 4, 6, 8]           # velocity feedback gain K_d (1/s)
kf: [0.13, 0.05, 0.05, 0.10, 0.2, 0.2]   # force feedback gain K_f (1)
M: [0.2, 0.5, 0.5, 0.3, 0.1, 0.1]        # virtual mass (kg m^2)
omega: 30.0                      # admittance cut-off, D = omega M (rad/s)
g: 20.0                          # pseudo-derivative cut-off (rad/s)
g_dob: 10.0                      # disturbance observer cut-off (rad/s)
mode: velocity
