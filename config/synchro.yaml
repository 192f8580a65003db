# Synchro drive: three wheels steered and driven together; the body cannot rotate.
robot: {name: sync1}
drive: {type: synchro, wheel_radius: 0.08, wheel_distance: 0.25, wheel_count: 3}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
limits:                      # the body cannot rotate: no angular limits needed
  linear:  {x: {max_velocity: 0.8, max_acceleration: 0.8}, y: {max_velocity: 0.8, max_acceleration: 0.8}}
  max_wheel_speed: 12.0
  steering: {max_rate: 3.0}
