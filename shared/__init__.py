"""Code every LensDFF service imports: messages, wire codec, key layout, service runtime."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("lensdff")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
