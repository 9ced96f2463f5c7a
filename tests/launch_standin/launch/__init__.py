"""Stand-in for ROS 2 ``launch`` (tests only; see ../README.md): the base classes the real package exports
at its top level, and ``LaunchDescription``."""


class LaunchDescriptionEntity:
    """What a launch description may hold (actions, event handlers' entities)."""


class Action(LaunchDescriptionEntity):
    def __init__(self, **kwargs):
        if kwargs:  # the real Action takes only ``condition``, which the launch files do not use
            raise TypeError(f"unexpected keyword arguments {sorted(kwargs)}")


class Substitution:
    """A value resolved at launch time: ``perform(context)`` gives its text, ``describe()`` what --show-args
    prints."""

    def perform(self, context):
        raise NotImplementedError

    def describe(self):
        raise NotImplementedError


class SubstitutionFailure(RuntimeError):
    pass


class Event:
    pass


class LaunchDescription(LaunchDescriptionEntity):
    def __init__(self, initial_entities=None, *, deprecated_reason=None):
        self.entities = list(initial_entities) if initial_entities is not None else []
