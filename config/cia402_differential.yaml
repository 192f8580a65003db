# A differential robot on two CiA 402 (CANopen) velocity drives, e.g. hub-motor drivers or servo drives with a
# 10:1 gearbox and a 4096-count encoder. The bridge is the NMT master: at start-up it resets each drive's
# communication, maps the PDOs, sets the mode, heartbeats and ramps by SDO and enables the drive
# (0x06 → 0x07 → 0x0F); see the README, "CiA 402 drives".
robot: {name: r1}
drive: {type: differential, wheel_radius: 0.1, wheel_separation: 0.5}
can: {interface: virtual, channel: amr0}          # socketcan / can0 on a robot
protocol:
  profile: cia402
  host_node_id: 127                               # the bridge's heartbeat 0x77F, watched by the drives (0x1016)
  wheels:
    # eds: the shipped generic drive unless given (a vendor's EDS or DCF, relative to this file);
    # mode: pv (profile velocity, 3) or csv (cyclic synchronous velocity, 9: SYNC at control_rate);
    # ticks_per_rev: counts per motor revolution (0x6064); velocity_factor: drive velocity units per motor
    # revolution per second (default ticks_per_rev, i.e. counts/s; 60 for a drive that speaks rpm)
    left:  {node_id: 1, ticks_per_rev: 4096, gear_ratio: 10.0, mode: pv}
    right: {node_id: 2, ticks_per_rev: 4096, gear_ratio: 10.0, mode: pv, invert: true}
control: {control_rate: 50, heartbeat_rate: 10, heartbeat_timeout: 0.5}  # 0x1017 100 ms, 0x1016 500 ms
limits:                                           # also the drives' 0x6083 / 0x6084 / 0x6085
  linear:  {x: {max_velocity: 1.0, max_acceleration: 1.5, max_deceleration: 3.0}}
  angular: {z: {max_velocity: 2.0, max_acceleration: 4.0}}
  max_wheel_speed: 15.0                           # rad/s: (1.0 + 2.0·0.25) / 0.1
sim: {max_acceleration: 40.0}                     # rad/s², the wheel's worst: (3.0 + 4.0·0.25) / 0.1
