# Yellow cheese slice, leftward, low friction tray liner.
name: yellow_cheese
# max_contact_force: the profile's EI is a stiff mock-up's (a steel ruler's, issue 17), and at that
# EI no plan keeps under the cheese's crush force (16 N, crush_pressure x width x thickness):
# this job states the force its stiff mock-up takes (the former 200 EI / L_f^2). Plan meta.end
# reports crush_ratio, the planned force over the food's bound. Remove it with an honest EI.
dlo: {profile: yellow_cheese, max_contact_force: 110}
surface: {height: 0.0, mu_dlo_tray: 0.4, mu_tray_table: 0.5}
plane: {x: 0.06, y: 0.05, z: 0.0, yaw: -0.2}
start: {x: 0.10, y: 0.08, z: 0.22, yaw: -0.2}
target: {x: 0.0, direction: left}
