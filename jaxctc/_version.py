"""The version of jaxctc (one place: the package, result files and the command line read it)."""

__version__ = "0.1.0"
