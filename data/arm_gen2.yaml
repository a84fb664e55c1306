# Kinova Gen2 j2n6s300 limits (public figures; see DESIGN.md). Angles in rad, Kinova joint convention.
name: j2n6s300
joint_lower: [-1.0e9, 0.8203047, 0.3316126, -1.0e9, -1.0e9, -1.0e9]   # rad; -1e9: turns continuously (joint 2: 47 deg, joint 3: 19 deg)
joint_upper: [1.0e9, 5.4628806, 5.9515727, 1.0e9, 1.0e9, 1.0e9]       # rad (joint 2: 313 deg, joint 3: 341 deg)
joint_margin: 0.0349066                                                # rad (2 deg)
velocity_limit: [0.6283185, 0.6283185, 0.6283185, 0.8377580, 0.8377580, 0.8377580]  # rad/s (36, 48 deg/s)
torque_limit: [40.0, 80.0, 40.0, 20.0, 20.0, 20.0]                     # Nm
home: [3.1415927, 3.4033920, 2.0071286, 5.4977871, 2.1816616, 3.8397244]  # rad (180, 195, 115, 315, 125, 220 deg), see drivers/sim/model.py
