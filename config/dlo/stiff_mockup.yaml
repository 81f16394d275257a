# The stiff silicone mock-up of the steak slice the cell was first built and tested with: the
# former steak profile's numbers. EI is what a cantilever sag test of the mock-up gives (rho*A*g*L^3/EI
# ~ 0.05, gravity negligible: the gravity-free planner's regime). Plan this, not a food profile,
# while the planner has no gravity (issue 17); the bundled jobs use the mock-ups' EI inline.
name: stiff_mockup
length: 0.20
EI: 0.08
width: 0.06
thickness: 0.006
grasp_length: 0.02
density: 1050
color_bgr: [45, 50, 150]
source: "silicone mock-up, EI from its cantilever sag; the former steak profile (issue 17)"
# a silicone mock-up does not bruise: no crush pressure, the contact force bound is the job's
# max_contact_force (or the stiffness rule)
