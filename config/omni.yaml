# Omni: N Swedish 90° wheels (γ = 0) at α_i = 2πi/N, rolling tangentially.
robot: {name: omni1}
drive: {type: omni, wheel_radius: 0.05, wheel_distance: 0.2, wheel_count: 3}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
limits:                      # wheel: (0.8 + 2.0·0.2) / 0.05 = 24 rad/s
  linear:  {x: {max_velocity: 0.8, max_acceleration: 0.4}, y: {max_velocity: 0.8, max_acceleration: 0.4}}
  angular: {z: {max_velocity: 2.0, max_acceleration: 1.5}}
  max_wheel_speed: 24.0
