# Inverted pendulum, the paper's protocol (section 3.1, figure 1).
# Use:  optimizer --ros-args --params-file config/pendulum.yaml
#       simulator --ros-args --params-file config/pendulum.yaml   (and controller, monitor likewise)
# One '/**' block for every node: each node reads its own keys (msg_docs/optimizer.md, simulator.md,
# controller.md). A later '-p key:=value' overrides a value of this file.
/**:
  ros__parameters:
    # ---- every node ---------------------------------------------------------------------------------
    benchmark: pendulum            # plant + policy: inverted pendulum, Gibbs RBF policy (30 parameters)
    cpu: -1                        # pin the process to this CPU (-1: any); lockstep + ros evaluator: 0 for all three

    # ---- optimizer: the search (the paper's protocol) -------------------------------------------
    seed: 0                        # run seed: swarm, training and re-test random streams
    iterations: 200                # swarm sweeps (paper: 200)
    trajectories: 1                # M, fresh trajectories per fitness estimate (paper: 1)
    retest_trajectories: 500       # fresh trajectories the best is re-tested on, reporting only (paper: 500)
    swarm:
      size: 25                     # particles S (paper: 25, a 5 x 5 grid)
      topology: von_neumann        # informants: the 4 grid neighbours on a torus (paper)
      update: asynchronous         # particles move and are scored one at a time (paper)
      personal_best: reestimate    # re-estimate a personal best each time it is challenged (paper)
    evaluator: batch               # batch: compiled rollouts in-process; ros: through simulator + controller
    episode_timeout: 5.0           # ros evaluator: s without a step before an episode fails
    # pairs: [/mcsps/p0, /mcsps/p1]   # ros evaluator: the fleet's pair namespaces (`fleet --pairs N`); unset: this namespace's pair
    startup_timeout: 30.0          # ros evaluator: s to wait for the simulator and controller
    bag_path: ""                   # MCAP of the final best; "" = bags/pendulum_best_<seed>.mcap, "none" = no file
    bag_episodes: 3                # episodes of the final best policy in the MCAP
    display_controller: controller # controller node that gets each new best ("" = none)
    log_every: 10                  # log a progress line every N iterations
    checkpoint_path: ""            # checkpoint file, continued if it exists ("" = no checkpoints)
    checkpoint_every: 10           # iterations between two checkpoints
    final_selection: true          # after the run, pick the best of the personal bests tied with the best

    # ---- optimizer, evaluator external: tune another node's parameters (docs/tuning.md) ---------
    external:
      target_node: ""              # external: the node whose parameters are tuned (e.g. /pid_controller)
      # external.parameters: [kp, ki, kd]   # external: its double parameters (name[i]: an array element); unset
      # external.lower: [0.0, 0.0, 0.0]     # external: the search box's lower bounds, one per parameter; unset
      # external.upper: [2.5, 20.0, 0.01]   # external: its upper bounds (nothing outside the box is set); unset
      reset_service: ""            # external: the service that starts an episode (e.g. /reset)
      reset_type: std_srvs/srv/Trigger   # external: the reset service's type (or std_srvs/srv/Empty)
      seed_parameter: ""           # external: NODE:NAME of an integer parameter set to each episode's seed
      reward_topic: ""             # external: std_msgs/msg/Float64 per step, summed (or return_topic)
      return_topic: ""             # external: std_msgs/msg/Float64, the episode's return (or reward_topic)
      episode_duration: 0.0        # external: s per episode, /clock time with use_sim_time (0: use done_topic)
      done_topic: ""               # external: std_msgs/msg/Bool, true at the episode's end
      apply_best: true             # external: at the end, set the best values on the target

    # ---- simulator ---------------------------------------------------------------------------------
    mode: realtime                 # realtime: timer at dt = 0.1 s (paper's tau); lockstep: one step per command
    key: 0                         # realtime: rollout key of the episodes played
    first_episode: 0               # realtime: index of the first episode
    speed: 1.0                     # realtime: simulated seconds per wall-clock second
    loop: true                     # realtime: start the next episode when one ends (fall or 3000 steps)
    record_path: ""                # MCAP the simulator records every step to ("" = none)
