from . import Action, Event, Substitution
from .utilities import normalize_to_list_of_substitutions, perform_substitutions


class DeclareLaunchArgument(Action):
    def __init__(self, name, *, default_value=None, description=None, choices=None, **kwargs):
        super().__init__(**kwargs)
        self.name = name
        self.default_value = None if default_value is None else normalize_to_list_of_substitutions(default_value)
        if choices is not None:
            if len(choices) == 0:
                raise RuntimeError("Provided choices arg is empty. Use None to ignore the choice list.")
            if default_value is not None and not isinstance(default_value, (Substitution, list)) \
                    and default_value not in choices:
                raise RuntimeError('Provided default_value "{}" is not in provided choices "{}".'.format(
                    default_value, choices))
        if description is None:
            self.description = "no description given" if choices is None else "One of: " + str(choices)
        else:
            self.description = description
            if choices is not None:
                if not self.description.endswith("."):
                    self.description += "."
                self.description += " Valid choices are: " + str(choices)
        self.choices = choices

    def execute(self, context):
        """As the real action when the launch visits it: the default if no value was given, then the choices."""
        if self.name not in context.launch_configurations:
            if self.default_value is None:
                raise RuntimeError('Required launch argument "{}" was not provided.'.format(self.name))
            context.launch_configurations[self.name] = perform_substitutions(context, self.default_value)
        if self.choices is not None:
            value = context.launch_configurations[self.name]
            if value not in self.choices:
                raise RuntimeError('Argument "{}" provided value "{}" is not valid. Valid options are: {}'.format(
                    self.name, value, self.choices))


class EmitEvent(Action):
    def __init__(self, *, event, **kwargs):
        super().__init__(**kwargs)
        if not isinstance(event, Event):
            raise RuntimeError("EmitEvent() expected an event instance, got '{}'.".format(event))
        self.event = event


class RegisterEventHandler(Action):
    def __init__(self, event_handler, **kwargs):
        super().__init__(**kwargs)
        self.event_handler = event_handler
