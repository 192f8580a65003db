# Omnidrive: two independently steerable, driven wheels at (±d, 0) on the longitudinal axis.
robot: {name: od1}
drive: {type: omnidrive, wheel_radius: 0.1, wheel_distance: 0.35}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
limits:
  linear:  {x: {max_velocity: 1.0, max_acceleration: 1.0}, y: {max_velocity: 0.5, max_acceleration: 0.5}}
  angular: {z: {max_velocity: 1.5, max_acceleration: 1.5}}
  max_wheel_speed: 15.0
  steering: {max_rate: 3.0}
