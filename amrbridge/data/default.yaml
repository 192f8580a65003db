# The embedded default robot (`amrbridge run` with no --config, `make run`):
# a differential drive on python-can's in-process virtual bus, the built-in drive firmware simulator in the
# same process, and a Zenoh router on loopback only (tcp/127.0.0.1:7447: where ROS 2 nodes with rmw_zenoh look
# for their router) that also speaks ROS 2 (odom, tf, joint_states, cmd_vel).
robot: {name: r1}
drive:
  type: differential
  wheel_radius: 0.1         # m
  wheel_separation: 0.5     # m, between the wheel contact points
  odometry: {integration: exact}
can: {interface: virtual, channel: amr0}
protocol:
  profile: amr_drive
  wheels:
    left:  {node_id: 1, gear_ratio: 1.0, ticks_per_rev: 4096}
    right: {node_id: 2, gear_ratio: 1.0, ticks_per_rev: 4096}
zenoh:
  mode: router
  listen: [tcp/127.0.0.1:7447]
  connect: []
control: {control_rate: 50, cmd_vel_timeout: 0.5}
# Conservative limits within what the simulated drives can do (sim.max_acceleration: 20 rad/s² per wheel).
# A wheel's rim speed is v ± ω·d (d = 0.25 m), its angular speed that over r = 0.1 m:
#   speed  (1.0 m/s + 2.0 rad/s · 0.25 m) / 0.1 m   = 15 rad/s     (= max_wheel_speed)
#   accel  (1.0 m/s² + 3.0 rad/s² · 0.25 m) / 0.1 m = 17.5 rad/s²  (< 20)
limits:
  linear:  {x: {max_velocity: 1.0, max_acceleration: 1.0}}     # m/s, m/s² (deceleration: the same)
  angular: {z: {max_velocity: 2.0, max_acceleration: 3.0}}     # rad/s, rad/s²
  max_wheel_speed: 15.0                                        # rad/s: the whole twist is scaled down
# The simulated drives stop when setpoints are missing for 0.2 s (real amr_drive firmware: 50 ms); the
# in-process simulator shares the bridge's event loop, which a busy machine can stall for longer than 50 ms.
sim: {watchdog: 0.2}
# ROS 2 (rmw_zenoh's wire format): /odom, /tf, /joint_states out, /cmd_vel (Twist or TwistStamped) in
ros2: {enabled: true}
