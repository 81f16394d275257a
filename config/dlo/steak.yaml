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
# crush_pressure: raw beef in compression across the fibres takes tens of kPa before it is
# permanently marked (its fracture stress in uniaxial compression is of order 10^4-10^5 Pa; the
# connective tissue makes it the firmest of the four). 60 kPa, an estimate of that order (measure
# it on the food: a press test with the cell's F/T sensor); bound 60 kPa x 60 mm x 6 mm = 21.6 N.
crush_pressure: 60000   # Pa
