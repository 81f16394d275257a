# Thin bass fillet, rightward, 2-D (start and plane share the yaw).
name: bass_fillet
dlo: {profile: bass_fillet}
surface: {height: 0.0, mu_dlo_tray: 0.5, mu_tray_table: 0.5}
plane: {x: -0.08, y: -0.05, z: 0.0, yaw: 0.0}
start: {x: -0.12, y: -0.05, z: 0.26, yaw: 0.0}
target: {x: 0.0, direction: right}
clearance: 0.013   # m: release height of the fingers; this strip cannot bend tighter than its thickness (min bend radius)
