# Omni: N Swedish 90° wheels (γ = 0) at α_i = 2πi/N, rolling tangentially.
robot: {name: omni1}
drive: {type: omni, wheel_radius: 0.05, wheel_distance: 0.2, wheel_count: 3}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
