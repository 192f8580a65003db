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
