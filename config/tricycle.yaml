# Tricycle: steered, driven front wheel; fixed rear wheels with encoders. P = rear axle centre.
robot: {name: tri1}
drive: {type: tricycle, wheel_radius: 0.1, wheelbase: 0.6, wheel_separation: 0.5}
can: {interface: virtual, channel: amr0}
protocol: {profile: amr_drive}
