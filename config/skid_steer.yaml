# Skid-steer: four fixed wheels that skid sideways when turning (odometry: ICR on the lateral axis).
robot: {name: skid1}
drive: {type: skid_steer, wheel_radius: 0.12, wheel_separation: 0.55, wheelbase: 0.45}
can: {interface: virtual, channel: amr0}
protocol:
  profile: amr_drive
  wheels:
    front_left:  {node_id: 1}
    rear_left:   {node_id: 2}
    rear_right:  {node_id: 3}
    front_right: {node_id: 4}
limits:                      # wheel: (1.2 + 1.5·0.275) / 0.12 ≈ 13.4 rad/s
  linear:  {x: {max_velocity: 1.2, max_acceleration: 1.0}}
  angular: {z: {max_velocity: 1.5, max_acceleration: 2.0}}
  max_wheel_speed: 14.0
