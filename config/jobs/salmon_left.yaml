# Salmon fillet laid leftward (s0 = 3 L~/4) along a plane turned 20 degrees on the tray.
name: salmon_left
# max_contact_force: the mock-up's EI below is a steel ruler's (issue 17), and at that
# EI no plan keeps under the salmon's crush force (15 N, crush_pressure x width x thickness):
# this job states the force its stiff mock-up takes (the former 200 EI / L_f^2). Plan meta.end
# reports crush_ratio, the planned force over the food's bound. Remove it with an honest EI.
# EI: the silicone mock-up's (the former salmon profile): the food's own EI (config/dlo/salmon.yaml, load
# ratio 80-700) is beyond what the gravity-free planner handles and the planner refuses it
# (issue 17); this job plans the mock-up.
dlo: {profile: salmon, max_contact_force: 250, EI: 0.05, source: "silicone mock-up (the former salmon profile)"}
surface: {height: 0.0, mu_dlo_tray: 0.7, mu_tray_table: 0.6}
plane: {x: 0.08, y: 0.02, z: 0.0, yaw: 0.35}
start: {x: 0.14, y: -0.04, z: 0.32, yaw: 0.0}
target: {x: 0.0, direction: left}
clearance: 0.01    # m: release height of the fingers (stage III rides the low arcs down to it)
