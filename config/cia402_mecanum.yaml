# A four-wheel mecanum base (PRIAMOS layout, see mecanum.yaml) on four CiA 402 drives in cyclic synchronous
# velocity mode: the bridge sends SYNC at control_rate, the drives apply RPDO1 and answer TPDO1 on every SYNC.
# These drives report velocity in rpm (velocity_factor 60) and position in 10000 counts per motor revolution.
robot: {name: mec1}
drive: {type: mecanum, wheel_radius: 0.076, wheelbase: 0.5, track_width: 0.5}
can: {interface: virtual, channel: amr0}
protocol:
  profile: cia402
  wheels:
    front_left:  {node_id: 1, ticks_per_rev: 10000, velocity_factor: 60, gear_ratio: 10.0, mode: csv}
    rear_left:   {node_id: 2, ticks_per_rev: 10000, velocity_factor: 60, gear_ratio: 10.0, mode: csv}
    rear_right:  {node_id: 3, ticks_per_rev: 10000, velocity_factor: 60, gear_ratio: 10.0, mode: csv, invert: true}
    front_right: {node_id: 4, ticks_per_rev: 10000, velocity_factor: 60, gear_ratio: 10.0, mode: csv, invert: true}
control: {control_rate: 100}
limits:                                           # also the drives' ramps
  linear:  {x: {max_velocity: 1.0, max_acceleration: 1.0}, y: {max_velocity: 0.5, max_acceleration: 1.0}}
  angular: {z: {max_velocity: 1.5, max_acceleration: 3.0}}
  max_wheel_speed: 30.0                           # rad/s: (1.0 + 0.5 + (0.25 + 0.25)·1.5) / 0.076 ≈ 29.6
sim: {max_acceleration: 50.0}                     # rad/s², the wheel's worst: (√2 + 3.0·0.354) / (0.076·cos 45°) ≈ 46
