# Salmon fillet laid leftward (s0 = 3 L~/4) along a plane turned 20 degrees on the tray.
name: salmon_left
dlo: {profile: salmon}
surface: {height: 0.0, mu_dlo_tray: 0.7, mu_tray_table: 0.6}
plane: {x: 0.08, y: 0.02, z: 0.0, yaw: 0.35}
start: {x: 0.14, y: -0.04, z: 0.32, yaw: 0.0}
target: {x: 0.0, direction: left}
clearance: 0.021   # m: release height of the fingers; this strip cannot bend tighter than its thickness (min bend radius)
