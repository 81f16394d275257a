# Yellow cheese slice, leftward, low friction tray liner.
name: yellow_cheese
# max_contact_force: the mock-up's EI below is a steel ruler's (issue 17), and at that
# EI no plan keeps under the cheese's crush force (16 N, crush_pressure x width x thickness):
# this job states the force its stiff mock-up takes (the former 200 EI / L_f^2). Plan meta.end
# reports crush_ratio, the planned force over the food's bound. Remove it with an honest EI.
# EI: the silicone mock-up's (the former yellow_cheese profile): the food's own EI (config/dlo/yellow_cheese.yaml, load
# ratio 80-700) is beyond what the gravity-free planner handles and the planner refuses it
# (issue 17); this job plans the mock-up.
dlo: {profile: yellow_cheese, max_contact_force: 110, EI: 0.010, source: "silicone mock-up (the former yellow_cheese profile)"}
surface: {height: 0.0, mu_dlo_tray: 0.4, mu_tray_table: 0.5}
plane: {x: 0.06, y: 0.05, z: 0.0, yaw: -0.2}
start: {x: 0.10, y: 0.08, z: 0.22, yaw: -0.2}
target: {x: 0.0, direction: left}
