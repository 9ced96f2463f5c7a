"""Load a launch file against the stand-in and build its nodes' command lines, as launch/launch_ros would."""

import importlib.util
import os
import sys
import tempfile

import yaml

HERE = os.path.dirname(os.path.abspath(__file__))


def load(path):
    """``generate_launch_description()`` of the launch file ``path``, with the stand-in on sys.path (the real
    ``ros2 launch`` wraps what this raises in an InvalidLaunchFileError)."""
    sys.path.insert(0, HERE)
    try:
        spec = importlib.util.spec_from_file_location(os.path.basename(path).split(".")[0], path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.generate_launch_description()
    finally:
        sys.path.remove(HERE)


def show_args(description):
    """What ``ros2 launch PACKAGE FILE --show-args`` prints for ``description`` (ros2launch's
    print_arguments_of_launch_description, without conditional arguments, which the files do not use)."""
    from launch.actions import DeclareLaunchArgument

    lines = ["Arguments (pass arguments as '<name>:=<value>'):"]
    declared = [e for e in description.entities if isinstance(e, DeclareLaunchArgument)]
    for arg in declared:
        msg = f"\n    '{arg.name}':\n        {arg.description}"
        if arg.default_value is not None:
            msg += "\n        (default: {})".format(" + ".join(t.describe() for t in arg.default_value))
        lines.append(msg)
    if not declared:
        lines.append("\n  No arguments.")
    return "\n".join(lines) + "\n"


class Context:
    """A launch of ``description`` with the command-line ``arguments`` (``name:=value``, as str) and the package
    share folders ``shares``: the arguments become launch configurations, then the entities are visited in
    order as launch visits them (an action whose condition does not hold is skipped; each DeclareLaunchArgument
    sets its default if no value was given and checks its choices; each Node sees the configurations set before
    it; each RegisterEventHandler adds its handler to ``event_handlers``). As in the real launch an undeclared
    argument is accepted (and unused); a declared one without a default must be given."""

    def __init__(self, description, arguments, shares):
        from launch.actions import DeclareLaunchArgument
        from launch_ros.actions import Node

        self.shares = shares
        self.launch_configurations = {str(k): str(v) for k, v in arguments.items()}
        self.warnings = []                     # what launch_ros logs as warnings (a params file that is not one)
        declared = [e for e in description.entities if isinstance(e, DeclareLaunchArgument)]
        missing = [a for a in declared if a.default_value is None and a.name not in self.launch_configurations]
        if missing:
            a = missing[0]
            raise RuntimeError("Included launch description missing required argument '{}' (description: '{}'), "
                               "given: [{}]".format(a.name, a.description, ", ".join(self.launch_configurations)))
        from launch.actions import RegisterEventHandler

        self._seen_by = {}
        self.event_handlers = []               # the handlers registered (their actions' conditions held)
        for entity in description.entities:
            # As Action.visit: an action with a condition runs only if it holds, evaluated when reached.
            if getattr(entity, "condition", None) is not None and not entity.condition.evaluate(self):
                continue
            if isinstance(entity, DeclareLaunchArgument):
                entity.execute(self)
            elif isinstance(entity, Node):
                self._seen_by[id(entity)] = dict(self.launch_configurations)
            elif isinstance(entity, RegisterEventHandler):
                self.event_handlers.append(entity.event_handler)

    def resolve(self, subs, node=None):
        """The text of a normalised list of substitutions (as launch's perform_substitutions), with the
        configurations ``node`` saw when the launch reached it."""
        from launch.utilities import perform_substitutions

        if node is None:
            return perform_substitutions(self, subs)
        current = self.launch_configurations
        self.launch_configurations = self._seen_by[id(node)]
        try:
            return perform_substitutions(self, subs)
        finally:
            self.launch_configurations = current

    @property
    def values(self):
        return self.launch_configurations


def nodes(description, context=None):
    """The description's nodes; with ``context``, those the launch started (their conditions held)."""
    from launch_ros.actions import Node

    return [e for e in description.entities if isinstance(e, Node) and (context is None or id(e) in context._seen_by)]


def _yaml_value(name, text):
    """A dict parameter's substituted text typed as launch_ros types it (evaluate_parameter_dict)."""
    value = yaml.safe_load(text if text else "''")
    if type(value) not in (bool, int, float, str, bytes):
        raise TypeError(f"Allowed value types are bytes, bool, int, float, str, Sequence[bool], Sequence[int], "
                        f"Sequence[float], Sequence[str]. Got {type(value)} for \"{name}\".")
    return value


def parameters(node, context):
    """The node's parameters resolved, in order: params-file paths (str) and dicts of typed values."""
    out = []
    for p in node.parameters:
        if isinstance(p, dict):
            resolved = {}
            for key, value in p.items():
                name = context.resolve(list(key), node)
                if isinstance(value, tuple):
                    resolved[name] = _yaml_value(name, context.resolve(list(value), node))
                else:
                    resolved[name] = value
            out.append(resolved)
        else:
            out.append(context.resolve(p, node))
    return out


def _namespace(node, context):
    """launch_ros: the namespace prefixed with the ``ros_namespace`` configuration when relative, made absolute,
    trailing '/' stripped, validated as rclpy validates it; None without a namespace."""
    base = context._seen_by[id(node)].get("ros_namespace")
    ns = None if node.namespace is None else context.resolve(node.namespace, node)
    if base is None and ns is None:
        return None
    if ns is None:
        combined = base
    elif not base or ns.startswith("/"):
        combined = ns
    else:
        combined = ("" if base == "/" else base) + "/" + ns
    if combined != "/":
        combined = combined.rstrip("/")
    combined = combined if combined.startswith("/") else "/" + combined
    from rclpy.validate_namespace import validate_namespace

    validate_namespace(combined)
    return combined


def command(node, context, params_dir=None):
    """The argv launch_ros starts (``params_dir``: where dict parameters become params files, one per dict), or
    with ``params_dir=None`` the equivalent hand-typed form with ``-p name:=value`` for each dict entry. As the
    real Node: executable, arguments, ``--ros-args`` (always), ``-r __node:=``, ``-r __ns:=``, one
    ``--params-file`` per file or dict (a params-file path that is not a file is skipped with a warning),
    remappings."""
    argv = [context.resolve(node.executable, node)] + [context.resolve(a, node) for a in node.arguments]
    if node.ros_arguments:
        argv += ["--ros-args"] + [context.resolve(a, node) for a in node.ros_arguments]
    argv.append("--ros-args")
    if node.name is not None:
        argv += ["-r", f"__node:={context.resolve(node.name, node)}"]
    namespace = _namespace(node, context)
    if namespace is not None:
        argv += ["-r", f"__ns:={namespace}"]
    for p in parameters(node, context):
        if isinstance(p, str):
            if not os.path.isfile(p):
                context.warnings.append(f"Parameter file path is not a file: {p}")
                continue
            argv += ["--params-file", p]
        elif params_dir is None:
            argv += [a for k, v in p.items() for a in ("-p", f"{k}:={yaml.safe_dump(v).splitlines()[0]}")]
        else:
            fd, path = tempfile.mkstemp(prefix="launch_params_", dir=params_dir)
            with os.fdopen(fd, "w") as f:
                key = "/**"                    # launch_ros: the node's full name only when both are given
                if node.name is not None and namespace is not None:
                    key = namespace.rstrip("/") + "/" + context.resolve(node.name, node)
                yaml.dump({key: {"ros__parameters": p}}, f, default_flow_style=False)
            argv += ["--params-file", path]
    for src, dst in node.remappings:
        argv += ["-r", f"{context.resolve(src, node)}:={context.resolve(dst, node)}"]
    return argv
