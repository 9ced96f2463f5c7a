import collections.abc

from . import LaunchDescriptionEntity


class OnProcessExit:
    """As the real handler: the target is a process action (launch_ros' Node is one), a callable or None; the
    entities to run on exit are launch description entities (or a callable)."""

    def __init__(self, *, target_action=None, on_exit, **kwargs):
        from launch_ros.actions import Node  # the stand-in's only process action (ExecuteLocal in launch)

        if kwargs:
            raise TypeError(f"unexpected keyword arguments {sorted(kwargs)}")
        if not isinstance(target_action, (Node, type(None))) and not callable(target_action):
            raise TypeError("action_matcher must be an 'ExecuteLocal' instance or a callable")
        self.target_action = target_action
        if callable(on_exit):
            self.on_exit = on_exit
        else:
            entities = list(on_exit) if isinstance(on_exit, collections.abc.Iterable) else [on_exit]
            for entity in entities:
                if not isinstance(entity, LaunchDescriptionEntity):
                    raise TypeError("expected all items in 'on_event' iterable to be of type "
                                    "'LaunchDescriptionEntity' but got '{}'".format(type(entity)))
            self.on_exit = entities
