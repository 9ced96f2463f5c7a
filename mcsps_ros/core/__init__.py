"""The algorithm and its plants: plants, policies, compiled rollouts, the swarm, the search, the policy
gradient, trials in lockstep. Pure Python, numpy and numba: no ROS import."""
