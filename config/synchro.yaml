# Synchro drive: three wheels steered and driven together; the body cannot rotate.
robot: {name: sync1}
drive: {type: synchro, wheel_radius: 0.08, wheel_distance: 0.25, wheel_count: 3}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
