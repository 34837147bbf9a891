"""servoid.edge — the floor of third-party wrappers that sim, drivers and service share.

What lives here: the zenoh session config (:mod:`.bus`), the loopback policy every socket obeys
(:mod:`.net`), pymavlink set up for MAVLink 2 (:mod:`.mavlink`, :mod:`.mavlink_frames`,
:mod:`.tlog`) and its DataFlash reader (:mod:`.dataflash`), PX4 ULogs through pyulog (:mod:`.ulog`),
DroneCAN over python-can (:mod:`.dronecan`), CSV/NPZ data files (:mod:`.files`), rerun with its
analytics off and the shared plot builders (:mod:`.recording`), OpenBLAS's thread count
(:mod:`.blas`) and the CLI plumbing: parser, one-line usage errors, stop on SIGINT/SIGTERM
(:mod:`.cli`).

May import: :mod:`servoid.core` and third-party packages, nothing else of servoid. Importing the
package imports none of the wrapped libraries: import the module you need.
"""
