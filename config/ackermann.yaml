# Ackermann: rear fixed wheels, front steerable wheels on an Ackermann linkage, encoders on all four.
robot: {name: car1}
drive: {type: ackermann, wheel_radius: 0.15, wheelbase: 1.0, track_width: 0.7}
can: {interface: virtual, channel: amr0}
protocol:
  profile: amr_drive
  wheels:
    rear_left:   {node_id: 1}
    rear_right:  {node_id: 2}
    front_left:  {node_id: 3}
    front_right: {node_id: 4}
# A small car: reverse slower than forward; the front wheels turn at most 35°, so it cannot turn in place:
# its tightest turn has radius R = wheelbase / tan 35° + track / 2 ≈ 1.78 m (curvature 0.56 /m). The limits
# keep every ramp and every saturated command within that curvature (ω/v ≤ 0.5 /m: angular / linear
# velocity and acceleration), because limiting each axis on its own changes a path's curvature.
# Wheel accel ≤ (2.0 + 0.5 · 1.06) / 0.15 ≈ 17 rad/s² (front wheels 1.06 m from the rear axle centre).
limits:
  linear:  {x: {max_velocity: 2.0, min_velocity: -1.0, max_acceleration: 1.0, max_deceleration: 2.0}}
  angular: {z: {max_velocity: 0.5, max_acceleration: 0.5}}
  max_wheel_speed: 16.0                                 # rad/s (2.4 m/s at the rim)
  steering: {min_angle: -35deg, max_angle: 35deg, max_rate: 60deg/s}
