"""Package exceptions; every error raised at a public boundary derives from CrossPCRError."""


class CrossPCRError(Exception):
    """Base class of all errors raised by this package."""


class InputError(CrossPCRError, ValueError):
    """An input cloud, matrix or file is malformed (wrong shape, dtype, empty, non-finite)."""


class ConfigError(CrossPCRError, ValueError):
    """A configuration key is unknown or its value is out of range; the message names the key."""


class RegistrationError(CrossPCRError, RuntimeError):
    """Registration could not run at all (as opposed to running and rejecting its answer)."""


class MissingDependencyError(CrossPCRError, ImportError):
    """An optional dependency is missing; the message gives the install command."""
