# The bundled default job: a steak strip laid rightward on the tray, with a
# semi-spatial transport (the gripper turns from yaw 0.35 rad to the plane's yaw).
name: default
# max_contact_force: the mock-up's EI below is a steel ruler's (issue 17), and at that
# EI no plan keeps under the steak's crush force (21.6 N, crush_pressure x width x thickness):
# this job states the force its stiff mock-up takes (the former 200 EI / L_f^2). Plan meta.end
# reports crush_ratio, the planned force over the food's bound. Remove it with an honest EI.
# EI: the silicone mock-up's (stiff_mockup.yaml, the former steak profile): the food's own EI (config/dlo/steak.yaml, load
# ratio 80-700) is beyond what the gravity-free planner handles and the planner refuses it
# (issue 17); this job plans the mock-up.
dlo: {profile: steak, max_contact_force: 494, EI: 0.08, source: "silicone mock-up (stiff_mockup.yaml, the former steak profile)"}
surface: {height: 0.0, mu_dlo_tray: 0.6, mu_tray_table: 0.5}
plane: {x: -0.08, y: 0.0, z: 0.0, yaw: 0.0}
start: {x: -0.16, y: 0.06, z: 0.30, yaw: 0.35}
target: {x: 0.0, direction: right}
clearance: 0.01
