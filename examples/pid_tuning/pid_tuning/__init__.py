"""pid_tuning: a DC-motor simulator and a PID speed controller as two lockstep ROS 2 nodes.

``motor`` (the plant), ``pid`` (the control law) and ``episode`` (a whole episode offline) are plain Python;
``simulator_node`` and ``controller_node`` are the rclpy nodes ``motor_simulator`` and ``pid_controller``.
"""
