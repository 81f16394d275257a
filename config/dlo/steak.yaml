# Silicone mock-up of a thin steak slice (6 mm). EI is the effective bending stiffness
# from a cantilever sag test (gravity-to-bending ratio rho*A*g*L^3/EI ~ 0.4).
name: steak
length: 0.20
EI: 0.08
width: 0.06
thickness: 0.006
grasp_length: 0.02
density: 1050
color_bgr: [45, 50, 150]
