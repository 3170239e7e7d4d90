"""studyapp: the application that composes protocols, policies, hardware and analysis into a study."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("studyapp")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
