"""The graph launcher behind ``spiral-avoid-launch`` (:mod:`spiral_avoid.launch`), one concern per module.

:mod:`.processes` starts and stops child processes (own session, ``PR_SET_PDEATHSIG``, the escalating
stop); :mod:`.config` says what a launch starts (:class:`~.config.GraphConfig`, the nodes' overrides);
:mod:`.graph` runs the graph's processes; :mod:`.monitor` follows it over ROS; :mod:`.failures` finds
nodes that died or hung and what took over; :mod:`.flight_plot` draws the flight; :mod:`.report` builds
and prints the outcome; :mod:`.args` checks the arguments and parameters before anything starts.
Nothing here imports rclpy at module level.
"""
