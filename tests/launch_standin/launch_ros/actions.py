import collections.abc

import yaml
from launch import Action, Substitution
from launch.utilities import ensure_argument_type, normalize_to_list_of_substitutions

# ExecuteProcess / ExecuteLocal keyword arguments a Node passes on (accepted, not used by the stand-in).
PROCESS_KEYWORDS = {"shell", "sigterm_timeout", "sigkill_timeout", "emulate_tty", "output", "output_format",
                    "cached_output", "log_cmd", "on_exit", "respawn", "respawn_delay", "respawn_max_retries",
                    "prefix", "cwd", "env", "additional_env"}


def normalize_parameter_dict(parameters, _prefix=None):
    """As launch_ros.utilities.normalize_parameter_dict: keys become tuples of substitutions (nested dicts
    flattened with '.'); a str value becomes the substitutions of its YAML dump, a Substitution stays one (both
    are parsed as YAML at launch), bool/int/float/bytes stay as they are, lists are kept."""
    from launch.substitutions import TextSubstitution

    if not isinstance(parameters, collections.abc.Mapping):
        raise TypeError("expected dict")
    normalized = {}
    for name, value in parameters.items():
        name = normalize_to_list_of_substitutions(name)
        if _prefix:
            name = list(_prefix) + [TextSubstitution(text=".")] + name
        if isinstance(value, collections.abc.Mapping):
            normalized.update(normalize_parameter_dict(value, _prefix=name))
        elif isinstance(value, str):
            normalized[tuple(name)] = tuple(normalize_to_list_of_substitutions(yaml.dump(value)))
        elif isinstance(value, Substitution):
            normalized[tuple(name)] = tuple(normalize_to_list_of_substitutions(value))
        elif isinstance(value, (float, bool, int, bytes)):
            normalized[tuple(name)] = value
        elif isinstance(value, collections.abc.Sequence):
            normalized[tuple(name)] = list(value)
        else:
            raise TypeError("Unexpected type for parameter value {}".format(repr(value)))
    return normalized


class Node(Action):
    """launch_ros' Node: what it checks and normalises when constructed (the command is built by
    ../standin.py as the real action builds it when executed)."""

    def __init__(self, *, executable, package=None, name=None, namespace=None, exec_name=None, parameters=None,
                 remappings=None, ros_arguments=None, arguments=None, condition=None, **kwargs):
        unknown = set(kwargs) - PROCESS_KEYWORDS
        if unknown:
            raise TypeError(f"unexpected keyword arguments {sorted(unknown)}")
        super().__init__(condition=condition)   # as ExecuteProcess passes it on to Action
        self.executable = normalize_to_list_of_substitutions(executable)
        self.package = None if package is None else normalize_to_list_of_substitutions(package)
        self.name = None if name is None else normalize_to_list_of_substitutions(name)
        self.namespace = None if namespace is None else normalize_to_list_of_substitutions(namespace)
        # ExecuteProcess normalises each item of the command: an item may be a flat list (concatenated).
        self.arguments = [normalize_to_list_of_substitutions(a) for a in (arguments or [])]
        self.ros_arguments = [normalize_to_list_of_substitutions(a) for a in (ros_arguments or [])]
        self.parameters = []
        if parameters is not None:
            ensure_argument_type(parameters, (list), "parameters", "Node")
            for p in parameters:
                if isinstance(p, collections.abc.Mapping):
                    self.parameters.append(normalize_parameter_dict(p))
                else:  # a params file path
                    self.parameters.append(normalize_to_list_of_substitutions(p))
        self.remappings = [(normalize_to_list_of_substitutions(s), normalize_to_list_of_substitutions(d))
                           for s, d in (remappings or [])]
        self.output = kwargs.get("output", "log")
