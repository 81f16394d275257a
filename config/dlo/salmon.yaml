# Silicone salmon-fillet mock-up (rho*A*g*L^3/EI ~ 1.1).
name: salmon
length: 0.22
EI: 0.05
width: 0.05
thickness: 0.010
grasp_length: 0.02
density: 1050
color_bgr: [80, 140, 250]
