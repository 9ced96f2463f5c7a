"""Load a launch file against the stand-in and build its nodes' command lines, as launch/launch_ros would."""

import importlib.util
import os
import sys
import tempfile

import yaml

HERE = os.path.dirname(os.path.abspath(__file__))


def load(path):
    """``generate_launch_description()`` of the launch file ``path``, with the stand-in on sys.path."""
    sys.path.insert(0, HERE)
    try:
        spec = importlib.util.spec_from_file_location(os.path.basename(path).split(".")[0], path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module.generate_launch_description()
    finally:
        sys.path.remove(HERE)


class Context:
    """Launch arguments (declared defaults, overridden by ``arguments``) and the package share folders."""

    def __init__(self, description, arguments, shares):
        from launch.actions import DeclareLaunchArgument

        self.shares = shares
        self.values = {}
        declared = [e for e in description.entities if isinstance(e, DeclareLaunchArgument)]
        for arg in declared:
            if arg.name in arguments:
                self.values[arg.name] = str(arguments[arg.name])
            elif arg.default_value is not None:
                self.values[arg.name] = self.resolve(arg.default_value)
            else:
                raise KeyError(f"launch argument {arg.name!r} has no default and was not given")
        unknown = set(arguments) - {a.name for a in declared}
        if unknown:
            raise KeyError(f"undeclared launch arguments {sorted(unknown)}")

    def resolve(self, value):
        from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
        from launch_ros.substitutions import FindPackageShare

        if isinstance(value, str):
            return value
        if isinstance(value, (list, tuple)):
            return "".join(self.resolve(v) for v in value)
        if isinstance(value, LaunchConfiguration):
            return self.values[value.variable_name]
        if isinstance(value, PathJoinSubstitution):
            return os.path.join(*(self.resolve(v) for v in value.substitutions))
        if isinstance(value, FindPackageShare):
            return self.shares[value.package]
        raise TypeError(f"the stand-in cannot resolve {value!r}")


def nodes(description):
    from launch_ros.actions import Node

    return [e for e in description.entities if isinstance(e, Node)]


def parameters(node, context):
    """The node's parameters resolved: params-file paths (str) and dicts, values typed from YAML text as
    launch_ros does for substitutions."""
    out = []
    for p in node.parameters:
        if isinstance(p, dict):
            out.append({k: v if isinstance(v, (bool, int, float)) else yaml.safe_load(context.resolve(v))
                        for k, v in p.items()})
        else:
            out.append(context.resolve(p))
    return out


def command(node, context, params_dir=None):
    """The argv launch_ros starts (``params_dir``: where dict parameters become params files), or with
    ``params_dir=None`` the equivalent hand-typed form with ``-p name:=value`` for each dict entry."""
    argv = [node.executable] + [context.resolve(a) for a in node.arguments]
    ros = []
    if node.name is not None:
        ros += ["-r", f"__node:={context.resolve(node.name)}"]
    if node.namespace is not None:
        ros += ["-r", f"__ns:={context.resolve(node.namespace)}"]
    for p in parameters(node, context):
        if isinstance(p, str):
            ros += ["--params-file", p]
        elif params_dir is None:
            ros += [a for k, v in p.items() for a in ("-p", f"{k}:={yaml.safe_dump(v).splitlines()[0]}")]
        else:
            fd, path = tempfile.mkstemp(prefix="launch_params_", suffix=".yaml", dir=params_dir)
            with os.fdopen(fd, "w") as f:
                yaml.safe_dump({"/**": {"ros__parameters": p}}, f)
            ros += ["--params-file", path]
    return argv + (["--ros-args"] + ros if ros else [])
