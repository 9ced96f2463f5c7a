class Node:
    def __init__(self, *, executable, package=None, name=None, namespace=None, parameters=None, arguments=None,
                 remappings=None, output="log"):
        self.executable, self.package, self.name, self.namespace = executable, package, name, namespace
        self.parameters, self.arguments = list(parameters or []), list(arguments or [])
        self.remappings, self.output = list(remappings or []), output
