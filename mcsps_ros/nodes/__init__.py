"""ROS 2 nodes of mcsps_ros: ``simulator``, ``controller``, ``optimizer`` and ``monitor``.

The nodes are thin: they translate between ROS messages and the core
(:mod:`mcsps_ros.core.problems`, :mod:`mcsps_ros.core.search`), which holds all the
physics, policies and swarm logic. ``msg_docs/`` documents their interface.
"""
