# Tune pid_controller's gains against motor_simulator's episodes with the mcsps_ros optimizer.
# Use:  optimizer --ros-args --params-file config/task.yaml
#       (with motor_simulator and pid_controller running, in the root namespace)
# The optimizer's parameters (mcsps_ros: msg_docs/optimizer.md); a later '-p key:=value' overrides one.
/mcsps/optimizer:
  ros__parameters:
    evaluator: external              # tune another node's parameters against another node's episodes
    external:
      target_node: /pid_controller   # the node whose parameters are tuned
      parameters: [kp, ki, kd]       # its double parameters, in the order of lower and upper
      lower: [0.0, 0.0, 0.0]         # the search box; inside the controller's own ranges
      upper: [2.5, 20.0, 0.01]       #   (kp <= 10, ki <= 100, kd <= 0.1): nothing outside is ever set
      reset_service: /reset          # starts an episode (after the gains and the seed are set)
      reset_type: std_srvs/srv/Trigger
      seed_parameter: "/motor_simulator:seed"   # set to each episode's seed before its reset
      return_topic: /episode_return  # the episode's return, one message (sum of the rewards)
      done_topic: /done              # the episode has ended
      apply_best: true               # at the end, set the best gains on pid_controller
    trajectories: 1                  # M, episodes per fitness estimate (each of a fresh seed)
    retest_trajectories: 8           # episodes the best is re-tested on (reporting only)
    swarm:
      size: 9                        # particles (a 3 x 3 von Neumann grid)
    iterations: 20                   # swarm sweeps: about 18 episodes each, 1.5 s of motor time apiece
    seed: 0                          # the run's seed: the swarm and every episode's seed
    episode_timeout: 10.0            # s from a reset's answer to its done before the episode counts as lost
    log_every: 1                     # a progress line per iteration
    display_controller: ""           # no built-in display controller to update
