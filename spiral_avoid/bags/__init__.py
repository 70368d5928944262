"""Record and replay encounters as rosbag2-compatible MCAP bags.

Modules:

- :mod:`~spiral_avoid.bags.writer`: :class:`~spiral_avoid.bags.writer.BagWriter`, a rosbag2 bag
  directory (``metadata.yaml`` version 9 + ``<dir>_0.mcap``, profile ``ros2``, ``ros2msg``
  schemas, CDR), crash-safe by periodic chunk flushes.
- :mod:`~spiral_avoid.bags.schemas`: complete message definitions in rosbag2's layout, RIHS01
  hashes, the rosbags typestore (plus ``msg_defs/``), reproducible CDR serialization.
- :mod:`~spiral_avoid.bags.reader`: :func:`~spiral_avoid.bags.reader.read_bag` for bag directories
  and bare ``.mcap`` files, damaged ones included (``truncated`` / ``corrupted``).
- :mod:`~spiral_avoid.bags.recorder`: the ``recorder`` node (``ros2 run spiral_avoid recorder``).
- :mod:`~spiral_avoid.bags.flight`: record an in-process flight as the graph would.
- :mod:`~spiral_avoid.bags.offline` / :mod:`~spiral_avoid.bags.graph`: the two replay modes;
  :mod:`~spiral_avoid.bags.report` compares with what the bag recorded;
  :mod:`~spiral_avoid.bags.replay` is ``spiral-avoid-replay``.

Bag contents (topics of :mod:`spiral_avoid.nodes.topics`, standard messages only): the replay
inputs ``/camera/bearing``, ``/vehicle/attitude``, ``/vehicle/velocity`` and, when the camera reports
sizes, ``/camera/angular_size``; ``/clock``; the avoidance
outputs (``/avoidance/*``, ``/vpc/output``, ``/supervisor/*``, ``/setpoint/active``); ground truth
``/sim/own/pose``, ``/sim/intruder/pose``, ``/sim/range``; the encounter specification (seed, kind,
geometry) as the JSON of ``/sim/encounter`` (``std_msgs/String``, latched) and, for bags written
here, in ``metadata.yaml`` ``custom_data`` (``encounter.json``, ``encounter.kind``,
``encounter.seed``). No non-standard record type is used, so ``msg_defs/`` is empty.

Time base: sim time. MCAP log time is the recorder's node clock at arrival (sim time with
``use_sim_time``); for in-process flight bags and replay bags it equals the header stamp. Replay
works on header stamps.
"""
