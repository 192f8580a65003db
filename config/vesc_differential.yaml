# A differential robot on two VESC motor controllers (29-bit ids, ERPM = rpm × pole pairs).
robot: {name: vesc1}
drive: {type: differential, wheel_radius: 0.08, wheel_separation: 0.42}
can: {interface: virtual, channel: amr0}
protocol:
  profile: vesc
  wheels:
    left:  {node_id: 23, gear_ratio: 5.0, pole_pairs: 7}
    right: {node_id: 24, gear_ratio: 5.0, pole_pairs: 7, invert: true}
limits:                      # wheel: (1.5 + 3.0·0.21) / 0.08 ≈ 27 rad/s, (1.0 + 2.0·0.21) / 0.08 ≈ 18 rad/s²
  linear:  {x: {max_velocity: 1.5, max_acceleration: 1.0}}
  angular: {z: {max_velocity: 3.0, max_acceleration: 2.0}}
  max_wheel_speed: 25.0
