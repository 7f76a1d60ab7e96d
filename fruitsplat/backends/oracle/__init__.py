"""Oracle backend (synthetic data only): the true surfaces the training views see, as a Field, the ceiling of any
field trained on these views."""

from fruitsplat.backends.oracle.backend import OracleBackend, OracleField
from fruitsplat.backends.oracle.config import OracleConfig

__all__ = ["OracleBackend", "OracleConfig", "OracleField"]
