"""LAMARL: LLM-aided multi-agent reinforcement learning for swarm shape assembly."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("lamarl")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
