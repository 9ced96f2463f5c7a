"""Stand-in for ROS 2 ``launch`` (tests only; see ../README.md)."""


class LaunchDescription:
    def __init__(self, entities=()):
        self.entities = list(entities)
