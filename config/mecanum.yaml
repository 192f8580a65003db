# Mecanum, the seed's PRIAMOS layout: α = 45°, 135°, −135°, −45°, γ = −45°, 45°, −45°, 45°
# (wheelbase = track_width puts the wheels at exactly ±45°). Wheels driven by ODrives (CANSimple).
robot: {name: mec1}
drive: {type: mecanum, wheel_radius: 0.076, wheelbase: 0.5, track_width: 0.5}
can: {interface: virtual, channel: amr0}
protocol:
  profile: odrive
  wheels:
    front_left:  {node_id: 0, gear_ratio: 10.0}
    rear_left:   {node_id: 1, gear_ratio: 10.0}
    rear_right:  {node_id: 2, gear_ratio: 10.0, invert: true}
    front_right: {node_id: 3, gear_ratio: 10.0, invert: true}
limits:                      # wheel: (vx + vy + (l_x + l_y)·ω) / r = (1.0 + 0.8 + 0.5·1.5) / 0.076 ≈ 34 rad/s
  linear:  {x: {max_velocity: 1.0, max_acceleration: 0.4}, y: {max_velocity: 0.8, max_acceleration: 0.4}}
  angular: {z: {max_velocity: 1.5, max_acceleration: 1.0}}
  max_wheel_speed: 30.0
