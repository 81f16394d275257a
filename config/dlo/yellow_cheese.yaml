# Yellow-cheese slice mock-up: the thinnest profile (rho*A*g*L^3/EI ~ 0.8).
name: yellow_cheese
length: 0.15
EI: 0.010
width: 0.08
thickness: 0.004
grasp_length: 0.015
density: 1100
color_bgr: [60, 200, 240]
# crush_pressure: the stress at which a semi-hard cheese fractures in uniaxial compression:
# Cheddar 46-59 kPa, Mozzarella 59-62 kPa (J. Nutr. Food Sci. 2 (2012) 136, table 4, 3.75 mm/min);
# Gouda of the same order (Luyten & van Vliet, Neth. Milk Dairy J. 50 (1996) 295-307). 50 kPa.
# The contact force bound is it over width x contact_length (default: the thickness): 16 N.
crush_pressure: 50000   # Pa
