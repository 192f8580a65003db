# Tricycle: steered, driven front wheel; fixed rear wheels with encoders. P = rear axle centre.
robot: {name: tri1}
drive: {type: tricycle, wheel_radius: 0.1, wheelbase: 0.6, wheel_separation: 0.5}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
limits:                      # the front wheel turns up to 75°: tightest turn 0.6 m / tan 75° ≈ 0.16 m
  linear:  {x: {max_velocity: 1.0, max_acceleration: 1.0}}
  angular: {z: {max_velocity: 1.5, max_acceleration: 1.5}}
  max_wheel_speed: 15.0
  steering: {min_angle: -75deg, max_angle: 75deg, max_rate: 2.0}
