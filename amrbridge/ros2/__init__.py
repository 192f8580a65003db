"""ROS 2 without a bridge process: the bridge speaks rmw_zenoh's wire format on its own Zenoh session.

* ``type_hash`` — REP-2011 RIHS01 type hashes from rosbags' message definitions (and the known values);
* ``names`` — ROS node, namespace and topic names; ``keys`` — data keys, liveliness tokens, the QoS chunk;
* ``attachment`` — the 33 bytes on every sample; ``cdr`` — one encoder per published message type, each
  ``compiled`` from rosbags' message definitions (a preallocated buffer, only the changing fields packed);
* ``config`` — the ``ros2:`` section;
* ``endpoints`` — the shell: the node, its publishers and its cmd_vel subscriptions on a zenoh session.

Everything but ``endpoints`` is pure (no zenoh, no I/O).
"""
