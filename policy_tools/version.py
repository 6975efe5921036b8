"""The version of the project's packages (one place: the package, the files it writes and the policy cache keys)."""
__version__ = "0.1.0"
