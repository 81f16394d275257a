# Silicone bass-fillet mock-up: thin and pale (rho*A*g*L^3/EI ~ 1.1).
name: bass_fillet
length: 0.18
EI: 0.015
width: 0.045
thickness: 0.006
grasp_length: 0.02
density: 1050
color_bgr: [205, 212, 222]
# crush_pressure: white-fish fillet is softer than salmon under the same puncture tests (it gapes
# and flakes; see salmon.yaml's sources): 25 kPa, an estimate of that order (measure it); bound 6.8 N.
# Below this strip's pinned-clamped buckling load (20.19 EI / L_f^2 = 11.8 N at this EI): pressed on
# its end it cannot bend at all without crushing -- this EI is a stiff mock-up's (issue 17).
crush_pressure: 25000   # Pa
