# Bicycle model with front and rear steering (δ_f, δ_r, l_f, l_r).
robot: {name: bike1}
drive: {type: bicycle, wheel_radius: 0.3, front_distance: 0.6, rear_distance: 0.5}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
limits:
  linear:  {x: {max_velocity: 1.5, max_acceleration: 1.0}, y: {max_velocity: 0.5, max_acceleration: 0.5}}
  angular: {z: {max_velocity: 0.5, max_acceleration: 0.5}}   # both wheels within ±45° on every ramp
  max_wheel_speed: 7.0                                  # rad/s (2.1 m/s at the rim)
  steering: {min_angle: -45deg, max_angle: 45deg, max_rate: 90deg/s}
