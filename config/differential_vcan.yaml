# The differential robot on a real SocketCAN interface (vcan0 in the integration tests, can0 on a robot).
robot: {name: r1}
drive: {type: differential, wheel_radius: 0.1, wheel_separation: 0.5}
can: {interface: socketcan, channel: vcan0, fd: false, bitrate: 1000000}
protocol:
  profile: amr_drive
  wheels:
    left:  {node_id: 1, ticks_per_rev: 4096}
    right: {node_id: 2, ticks_per_rev: 4096}
zenoh: {mode: peer, listen: [tcp/127.0.0.1:7447]}
limits:
  linear:  {x: {max_velocity: 1.0, max_acceleration: 1.0}}
  angular: {z: {max_velocity: 2.0, max_acceleration: 3.0}}
  max_wheel_speed: 15.0
