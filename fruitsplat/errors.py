"""Error types that name the file or key at fault, raised instead of tracebacks from deep inside libraries."""


class FruitsplatError(Exception):
    """Base class: a problem with the user's input or configuration, with a message saying what was expected."""


class DatasetError(FruitsplatError, ValueError):
    """A dataset on disk is missing, unreadable or inconsistent."""


class SfMError(FruitsplatError, RuntimeError):
    """Structure from motion failed or registered too few images."""


class ConfigError(FruitsplatError, ValueError):
    """A config value is out of range or inconsistent with another."""


class LockTimeout(FruitsplatError, TimeoutError):
    """Another job held a cache entry's lock for longer than lock_wait_s."""
