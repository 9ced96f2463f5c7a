"""``IfCondition`` and ``UnlessCondition`` as launch.conditions has them: the expression (substitutions) is
performed when the launch visits the action, stripped and lower-cased; 'true' or '1' holds, 'false' or '0' does
not, anything else (the empty string too) is the real InvalidConditionExpressionError."""

from . import Condition
from .utilities import normalize_to_list_of_substitutions, perform_substitutions

VALID_TRUE_EXPRESSIONS = ["true", "1"]
VALID_FALSE_EXPRESSIONS = ["false", "0"]


class InvalidConditionExpressionError(ValueError):
    def __init__(self, expression, unexpanded_expression, valid_expressions):
        super().__init__("invalid condition expression, expected one of [{}] but got '{}', expanded from '{}'".format(
            ", ".join(valid_expressions), expression, " + ".join(str(sub) for sub in unexpanded_expression)))


def evaluate_condition_expression(context, expression):
    expanded = perform_substitutions(context, expression).strip().lower()
    if expanded in VALID_TRUE_EXPRESSIONS:
        return True
    if expanded in VALID_FALSE_EXPRESSIONS:
        return False
    raise InvalidConditionExpressionError(expanded, expression, VALID_TRUE_EXPRESSIONS + VALID_FALSE_EXPRESSIONS)


class IfCondition(Condition):
    def __init__(self, predicate_expression):
        self._expression = normalize_to_list_of_substitutions(predicate_expression)
        super().__init__(predicate=lambda context: evaluate_condition_expression(context, self._expression))


class UnlessCondition(Condition):
    def __init__(self, predicate_expression):
        self._expression = normalize_to_list_of_substitutions(predicate_expression)
        super().__init__(predicate=lambda context: not evaluate_condition_expression(context, self._expression))
