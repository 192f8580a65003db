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
