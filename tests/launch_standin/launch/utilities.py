"""``normalize_to_list_of_substitutions``, ``perform_substitutions`` and ``ensure_argument_type`` as the real
``launch.utilities`` has them (same checks, same error texts)."""

import collections.abc
import inspect


def normalize_to_list_of_substitutions(subs):
    """A list of Substitutions from a str, a Substitution or a flat iterable of them: a nested list (or any
    other item) is refused with the real package's TypeError."""
    from . import Substitution
    from .substitutions import TextSubstitution

    def normalize(x):
        if isinstance(x, Substitution):
            return x
        if isinstance(x, str):
            return TextSubstitution(text=x)
        raise TypeError(
            "Failed to normalize given item of type '{}', when only "
            "'str' or 'launch.Substitution' were expected.".format(type(x)))

    if isinstance(subs, str):
        return [TextSubstitution(text=subs)]
    if isinstance(subs, Substitution):
        return [subs]
    return [normalize(y) for y in subs]


def perform_substitutions(context, subs):
    return "".join(sub.perform(context) for sub in subs)


def ensure_argument_type(argument, types, argument_name, caller=None):
    list_of_types = types if isinstance(types, collections.abc.Iterable) else [types]

    def check(arg, type_var):
        return isinstance(arg, type_var) or (inspect.isclass(type_var) and issubclass(arg.__class__, type_var))

    if not any(check(argument, t) for t in list_of_types):
        raise TypeError("{}xpected '{}' to be one of [{}], but got '{}' of type '{}'".format(
            "E" if caller is None else f"'{caller}' e", argument_name, ", ".join(str(x) for x in list_of_types),
            argument, type(argument)))
