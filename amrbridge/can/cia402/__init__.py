"""The ``cia402`` protocol profile: CANopen drives with the CiA 402 drive profile, on the ``canopen`` package.

- :mod:`~amrbridge.can.cia402.state402` — the 402 state machine, both ends (pure)
- :mod:`~amrbridge.can.cia402.od` — the PDO layout, EDS/DCF checks, the generated cantools Database
- :mod:`~amrbridge.can.cia402.units` — ``limits`` as drive accelerations (pure)
- :mod:`~amrbridge.can.cia402.bus_errors` — SocketCAN error frames → bus state (pure)
- :mod:`~amrbridge.can.cia402.master` — start-up and supervision of the drives in the bridge's asyncio shell

The bridge decodes the drives' TPDOs with the same compiled protocol as every other profile (the DBC is generated
from the layout and the EDS); the master does what a DBC cannot: NMT, SDO, the state machine, EMCY.
Nothing here is imported unless the profile is used (canopen is needed only then).
"""
