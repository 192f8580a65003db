# Three steerable standard wheels at 0°, 120°, −120° (the seed's CROMSCI).
robot: {name: cromsci}
drive: {type: steered, wheel_radius: 0.1, wheel_distance: 0.4}
can: {interface: virtual, channel: amr0}
protocol:
  profile: amr_drive
  wheels:
    w1: {node_id: 1}
    w2: {node_id: 2}
    w3: {node_id: 3}
limits:
  linear:  {x: {max_velocity: 1.0, max_acceleration: 1.0}, y: {max_velocity: 1.0, max_acceleration: 1.0}}
  angular: {z: {max_velocity: 1.0, max_acceleration: 1.0}}
  max_wheel_speed: 15.0
  steering: {max_rate: 3.0}
