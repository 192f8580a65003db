"""A Zenoh peer that knows nothing of amrbridge: only the plain ``zenoh`` package and the standard library.

Used by the end-to-end tests as a separate process, the way a teleop node or a navigation stack would talk to
the bridge. Usage::

    python e2e_client.py ENDPOINT PREFIX VX VY VZ SECONDS [SETTLE]

Publishes cmd_vel JSON at 20 Hz for SECONDS, then nothing for SETTLE seconds (default 1.5), while recording
pose samples and the last odom sample. Prints one JSON object: the pose when the commands stopped, the final
pose, the number of pose samples, and the last odom payload as hex (the test decodes the CDR).
"""

import json
import sys
import threading
import time

import zenoh


def main() -> int:
    endpoint, prefix = sys.argv[1], sys.argv[2]
    vx, vy, wz, seconds = (float(a) for a in sys.argv[3:7])
    settle = float(sys.argv[7]) if len(sys.argv) > 7 else 1.5
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    lock = threading.Lock()
    state = {"poses": 0, "last": None, "odom": None, "first_pose": threading.Event()}

    def on_pose(sample):
        with lock:
            state["poses"] += 1
            state["last"] = json.loads(sample.payload.to_bytes())
        state["first_pose"].set()

    def on_odom(sample):
        with lock:
            state["odom"] = sample.payload.to_bytes().hex()

    session = zenoh.open(conf)
    try:
        subs = [session.declare_subscriber(f"{prefix}/pose", on_pose),
                session.declare_subscriber(f"{prefix}/odom", on_odom)]
        pub = session.declare_publisher(f"{prefix}/cmd_vel", encoding=zenoh.Encoding.APPLICATION_JSON)
        if not state["first_pose"].wait(20):
            print(json.dumps({"error": "no pose within 20 s"}))
            return 1
        with lock:
            start = dict(state["last"])
        cmd = json.dumps({"vx": vx, "vy": vy, "wz": wz})
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            pub.put(cmd)
            time.sleep(0.05)
        with lock:
            at_stop = dict(state["last"])
        time.sleep(settle)
        with lock:
            out = {"start": start, "at_stop": at_stop, "final": state["last"], "poses": state["poses"],
                   "odom": state["odom"]}
        print(json.dumps(out))
        for s in subs:
            s.undeclare()
        pub.undeclare()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
