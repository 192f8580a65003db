# Omnidrive: two independently steerable, driven wheels at (±d, 0) on the longitudinal axis.
robot: {name: od1}
drive: {type: omnidrive, wheel_radius: 0.1, wheel_distance: 0.35}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
