# Thin bass fillet, rightward, 2-D (start and plane share the yaw).
name: bass_fillet
# max_contact_force: the mock-up's EI below is a steel ruler's (issue 17), and at that
# EI no plan keeps under the bass fillet's crush force (6.8 N, crush_pressure x width x thickness):
# this job states the force its stiff mock-up takes (the former 200 EI / L_f^2). Plan meta.end
# reports crush_ratio, the planned force over the food's bound. Remove it with an honest EI.
# EI: the silicone mock-up's (the former bass_fillet profile): the food's own EI (config/dlo/bass_fillet.yaml, load
# ratio 80-700) is beyond what the gravity-free planner handles and the planner refuses it
# (issue 17); this job plans the mock-up.
dlo: {profile: bass_fillet, max_contact_force: 117, EI: 0.015, source: "silicone mock-up (the former bass_fillet profile)"}
surface: {height: 0.0, mu_dlo_tray: 0.5, mu_tray_table: 0.5}
plane: {x: -0.08, y: -0.05, z: 0.0, yaw: 0.0}
start: {x: -0.12, y: -0.05, z: 0.26, yaw: 0.0}
target: {x: 0.0, direction: right}
clearance: 0.01    # m: release height of the fingers (stage III rides the low arcs down to it)
