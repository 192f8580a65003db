# Differential drive (two fixed standard wheels on one axis), the seed's first example.
robot: {name: r1}
drive:
  type: differential
  wheel_radius: 0.1          # m
  wheel_separation: 0.5      # m (2d)
  odometry: {integration: exact}
can: {interface: virtual, channel: amr0}
protocol:
  profile: amr_drive
  wheels:
    left:  {node_id: 1, ticks_per_rev: 4096}
    right: {node_id: 2, ticks_per_rev: 4096}
limits:                      # wheel: (1.0 + 2.0·0.25) / 0.1 = 15 rad/s, (1.0 + 3.0·0.25) / 0.1 = 17.5 rad/s²
  linear:  {x: {max_velocity: 1.0, max_acceleration: 1.0}}
  angular: {z: {max_velocity: 2.0, max_acceleration: 3.0}}
  max_wheel_speed: 15.0
