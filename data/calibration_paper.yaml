# Table I of Sakaino 2021: identified inertia about each joint axis.
# The paper prints the unit as "m Nm"; the values only make sense as kg m^2 (N m s^2 / rad).
arm: j2n6s300
source: paper Table I
inertia: [0.939, 1.32, 1.32, 0.363, 0.196, 0.246]   # kg m^2
viscous: [0, 0, 0, 0, 0, 0]                          # Nm s/rad (not given in the paper)
coulomb: [0, 0, 0, 0, 0, 0]                          # Nm (not given in the paper)
