class LaunchConfiguration:
    def __init__(self, variable_name):
        self.variable_name = variable_name


class PathJoinSubstitution:
    """Each part is a substitution, a string or a list of them (concatenated); parts are joined with '/'."""

    def __init__(self, substitutions):
        self.substitutions = list(substitutions)
