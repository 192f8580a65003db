# A generic drive from its wheel list: here Siegwart's "omni-steer" (one steerable standard wheel and two
# Swedish wheels), f_m = 2, f_s = 1, f_M = 3. Angles in radians; l = kinematic centre → wheel mount.
robot: {name: gen1}
drive:
  type: generic
  wheels:
    - {name: steer, type: steerable, alpha: 0.0, l: 0.3, radius: 0.1, heading: 0.0}
    - {name: s1, type: swedish, alpha: 2.0944, l: 0.3, radius: 0.05, beta: 3.14159265, gamma: 0.0}
    - {name: s2, type: swedish, alpha: -2.0944, l: 0.3, radius: 0.05, beta: 3.14159265, gamma: 0.0}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
limits:                      # Swedish wheels (r = 0.05 m): (0.6 + 1.5·0.3) / 0.05 = 21 rad/s
  linear:  {x: {max_velocity: 0.6, max_acceleration: 0.4}, y: {max_velocity: 0.6, max_acceleration: 0.4}}
  angular: {z: {max_velocity: 1.5, max_acceleration: 1.0}}
  max_wheel_speed: 22.0
  steering: {max_rate: 3.0}
