# A thin raw steak slice (6 mm x 60 mm). EI = E I with I = width thickness^3 / 12 = 1.08e-9 m^4 and
# E = 60 kPa: raw beef's small-strain modulus is 10^4-10^5 Pa (across the fibres in compression at
# the low end, along them in tension at the high end: Lepetit & Culioli, Meat Sci. 36 (1994) 203-237;
# passive muscle in compression, Van Loocke et al., J. Biomech. 39 (2006) 2999-3009). A slice bends
# about an axis across the fibres, so the along-fibre modulus counts: 60 kPa, an estimate of that
# order -- measure it (`dlo-cell measure JOB`). Load ratio rho A g L_f^3 / EI ~ 330: far past the
# gravity-free planner (planning/heavy.py GRAVITY_FREE_MAX_LOAD_RATIO); the bundled jobs plan the
# silicone mock-up (config/dlo/stiff_mockup.yaml's EI 0.08) instead.
name: steak
length: 0.20
EI: 6.5e-5
# density: raw lean beef 1050-1090 kg/m^3 (muscle ~1.06 g/cm^3; more fat, lighter)
source: "EI 6.5e-5 = E 60 kPa (raw beef, Lepetit & Culioli 1994) x I of 60 x 6 mm; density raw lean beef"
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
