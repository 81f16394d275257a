# Silicone salmon-fillet mock-up (rho*A*g*L^3/EI ~ 1.1).
name: salmon
length: 0.22
EI: 0.05
width: 0.05
thickness: 0.010
grasp_length: 0.02
density: 1050
color_bgr: [80, 140, 250]
# crush_pressure: raw Atlantic salmon muscle breaks under a flat-ended 12.5 mm cylinder at a few
# newtons (first break of the fibres; Morkore et al., J. Texture Stud. 40 (2009) 1-15; Jonsson et
# al., Aquac. Nutr. 7 (2001) 81-89): tens of kPa over the probe's 1.2 cm^2. 30 kPa, an estimate of
# that order (measure it on the food: a press test with the cell's F/T sensor); bound 15 N.
crush_pressure: 30000   # Pa
