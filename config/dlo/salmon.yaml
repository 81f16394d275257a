# A raw Atlantic salmon fillet strip (10 mm x 50 mm). EI = E I with I = 4.17e-9 m^4 and E = 30 kPa:
# raw salmon muscle is softer than beef (the crush tests below break it at a few newtons over
# 1.2 cm^2, their initial slope tens of kPa per unit strain); 30 kPa, an estimate of that order --
# measure it (`dlo-cell measure JOB`). Load ratio ~ 330: past the gravity-free planner; the bundled
# job plans the silicone mock-up's EI (0.05).
name: salmon
length: 0.22
EI: 1.25e-4
# density: fish muscle 1050-1080 kg/m^3, a fatty salmon fillet toward the low end
source: "EI 1.25e-4 = E 30 kPa (raw salmon, order of the crush tests' slope) x I of 50 x 10 mm; density fish muscle"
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
