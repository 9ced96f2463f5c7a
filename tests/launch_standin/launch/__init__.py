"""Stand-in for ROS 2 ``launch`` (tests only; see ../README.md): the base classes the real package exports
at its top level, and ``LaunchDescription``."""


class LaunchDescriptionEntity:
    """What a launch description may hold (actions, event handlers' entities)."""


class Condition:
    """As launch.Condition: ``evaluate(context)`` calls the predicate; without one it is False."""

    def __init__(self, *, predicate=None):
        self._predicate = predicate

    def evaluate(self, context):
        return self._predicate(context) if self._predicate is not None else False


class Action(LaunchDescriptionEntity):
    """As launch.Action: keyword-only ``condition`` (a Condition or None), evaluated when the launch visits the
    action, which runs only if it holds (``standin.Context``)."""

    def __init__(self, *, condition=None, **kwargs):
        if kwargs:  # the real Action takes only ``condition``
            raise TypeError(f"unexpected keyword arguments {sorted(kwargs)}")
        self.condition = condition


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
