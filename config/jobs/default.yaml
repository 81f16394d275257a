# The bundled default job: a steak strip laid rightward on the tray, with a
# semi-spatial transport (the gripper turns from yaw 0.35 rad to the plane's yaw).
name: default
dlo: {profile: steak}
surface: {height: 0.0, mu_dlo_tray: 0.6, mu_tray_table: 0.5}
plane: {x: -0.08, y: 0.0, z: 0.0, yaw: 0.0}
start: {x: -0.16, y: 0.06, z: 0.30, yaw: 0.35}
target: {x: 0.0, direction: right}
clearance: 0.01
