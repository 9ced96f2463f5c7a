import os

from . import Substitution, SubstitutionFailure
from .utilities import normalize_to_list_of_substitutions, perform_substitutions


class TextSubstitution(Substitution):
    def __init__(self, *, text):
        if not isinstance(text, str):
            raise TypeError("TextSubstitution expected Text object got '{}' instead.".format(type(text)))
        self.text = text

    def perform(self, context):
        return self.text

    def describe(self):
        return "'{}'".format(self.text)


class LaunchConfiguration(Substitution):
    def __init__(self, variable_name, *, default=None):
        self.variable_name = normalize_to_list_of_substitutions(variable_name)
        if default is not None:
            items = default if isinstance(default, (list, tuple)) else (default,)
            default = normalize_to_list_of_substitutions(
                [i if isinstance(i, (str, Substitution)) else str(i) for i in items])
        self.default = default

    def perform(self, context):
        name = perform_substitutions(context, self.variable_name)
        if name not in context.launch_configurations:
            if self.default is None:
                raise SubstitutionFailure("launch configuration '{}' does not exist".format(name))
            return perform_substitutions(context, self.default)
        return context.launch_configurations[name]

    def describe(self):
        return "LaunchConfig({})".format(" + ".join(s.describe() for s in self.variable_name))


class PathJoinSubstitution(Substitution):
    """Joins its parts with the platform's separator. Jazzy takes a FLAT list of str / Substitution: a part
    that is itself a list is refused (normalize_to_list_of_substitutions' TypeError)."""

    def __init__(self, substitutions):
        self.substitutions = normalize_to_list_of_substitutions(substitutions)

    def perform(self, context):
        return os.path.join(*(s.perform(context) for s in self.substitutions))

    def describe(self):
        return f"PathJoin('{' + '.join(s.describe() for s in self.substitutions)}')"
