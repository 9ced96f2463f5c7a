from launch import Substitution
from launch.utilities import normalize_to_list_of_substitutions, perform_substitutions


class PackageNotFoundError(KeyError):
    """ament_index_python's error for a package that is not installed."""


class FindPackageShare(Substitution):
    """The package's share folder; the stand-in's context maps package names to folders (``shares``)."""

    def __init__(self, package):
        self.package = normalize_to_list_of_substitutions(package)

    def perform(self, context):
        package = perform_substitutions(context, self.package)
        if package not in context.shares:
            raise PackageNotFoundError(f"package '{package}' not found, searching: {sorted(context.shares)}")
        return context.shares[package]

    def describe(self):
        return "{}(pkg={})".format(type(self).__name__, " + ".join(s.describe() for s in self.package))
