"""Monte-Carlo Swarm Policy Search (MCSPS) for ROS 2.

Core (no ROS import): :mod:`.plants`, :mod:`.policies`, :mod:`.rollout`,
:mod:`.problems`, :mod:`.swarm`, :mod:`.search`. ROS nodes live in
:mod:`.nodes` and are thin adapters over the core.
"""

__version__ = "0.1.0"
