# Silicone bass-fillet mock-up: thin and pale (rho*A*g*L^3/EI ~ 1.1).
name: bass_fillet
length: 0.18
EI: 0.015
width: 0.045
thickness: 0.006
grasp_length: 0.02
density: 1050
color_bgr: [205, 212, 222]
