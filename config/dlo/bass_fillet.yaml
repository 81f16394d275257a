# A thin raw sea-bass fillet strip (6 mm x 45 mm), pale. EI = E I with I = 8.1e-10 m^4 and E = 20 kPa:
# white fish muscle is softer than salmon (it gapes and flakes along its myocommata); 20 kPa, an
# estimate of that order -- measure it (`dlo-cell measure JOB`). Load ratio ~ 700: past the
# gravity-free planner; the bundled job plans the silicone mock-up's EI (0.015).
name: bass_fillet
length: 0.18
EI: 1.6e-5
# density: fish muscle 1050-1080 kg/m^3
source: "EI 1.6e-5 = E 20 kPa (raw white fish, an estimate below salmon's) x I of 45 x 6 mm; density fish muscle"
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
