# Silicone steak mock-up. EI is the effective bending stiffness measured by a
# cantilever sag test (gravity-to-bending ratio rho*A*g*L^3/EI ~ 0.7).
name: steak
length: 0.20
EI: 0.08
width: 0.06
thickness: 0.012
grasp_length: 0.02
density: 1050
color_bgr: [45, 50, 150]
