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
