# Yellow-cheese slice mock-up: the thinnest profile (rho*A*g*L^3/EI ~ 0.8).
name: yellow_cheese
length: 0.15
EI: 0.010
width: 0.08
thickness: 0.004
grasp_length: 0.015
density: 1100
color_bgr: [60, 200, 240]
