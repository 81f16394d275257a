# Yellow cheese slice, leftward, low friction tray liner.
name: yellow_cheese
dlo: {profile: yellow_cheese}
surface: {height: 0.0, mu_dlo_tray: 0.4, mu_tray_table: 0.5}
plane: {x: 0.06, y: 0.05, z: 0.0, yaw: -0.2}
start: {x: 0.10, y: 0.08, z: 0.22, yaw: -0.2}
target: {x: 0.0, direction: left}
