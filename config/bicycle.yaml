# Bicycle model with front and rear steering (δ_f, δ_r, l_f, l_r).
robot: {name: bike1}
drive: {type: bicycle, wheel_radius: 0.3, front_distance: 0.6, rear_distance: 0.5}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
