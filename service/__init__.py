"""MAGICIAN planner service: the planner core (pure torch, CPU or CUDA) and the Zenoh daemon.

``magician-service`` (or ``python -m magician.service``) runs the daemon; :class:`Dispatcher`
answers the same requests in-process, without Zenoh.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("magician")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
