# A semi-hard yellow-cheese slice (4 mm x 80 mm). EI = E I with I = 4.27e-10 m^4 and E = 250 kPa:
# semi-hard cheese (Gouda, Cheddar) has a small-strain modulus of 10^5-10^6 Pa (Luyten & van Vliet,
# Neth. Milk Dairy J. 50 (1996) 295-307; its fracture stress, below, is ~50 kPa at a strain of a
# few tenths); 250 kPa, an estimate of that order -- measure it. Load ratio ~ 80: past the
# gravity-free planner; the bundled job plans the silicone mock-up's EI (0.010).
name: yellow_cheese
length: 0.15
EI: 1.07e-4
# density: semi-hard cheese 1080-1150 kg/m^3
source: "EI 1.07e-4 = E 250 kPa (semi-hard cheese, Luyten & van Vliet 1996) x I of 80 x 4 mm; density semi-hard cheese"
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
