"""A composed config -> nothing, or one ConfigError naming the first key whose value is outside its domain.

Run before any stage, so a value that would spin for minutes, end in a traceback deep inside a library or
silently count nothing fails at once with the key and what it takes. Each field's domain is declared beside its
default (`fruitsplat.domains.knob`); they are what a key can mean, not tunings: `fruit.radius` must be a length, a
threshold a fraction, a count of steps at least one.
"""

from __future__ import annotations

from dataclasses import fields, is_dataclass
from typing import Any

from fruitsplat.domains import DOMAIN, Domain, open_fraction
from fruitsplat.errors import ConfigError


def _check(key: str, value: Any, domain: Domain) -> None:
    if value is None and domain.optional:
        return
    if not domain.check(value):
        raise ConfigError(f"{key}={value!r}: expected {domain.expected}")
    if domain.items is not None:
        for i, item in enumerate(value):
            _check(f"{key}.{i}", item, domain.items)


def check_domains(node: Any, prefix: str = "") -> None:
    """Every field of a typed config (a dataclass, nested ones and lists of them included) against the domain its
    `knob` declares; the first value outside raises a ConfigError naming its dotted key."""
    for f in fields(node):
        value, key = getattr(node, f.name), prefix + f.name
        if DOMAIN in f.metadata:
            _check(key, value, f.metadata[DOMAIN])
        if is_dataclass(value):
            check_domains(value, key + ".")
        elif isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                if is_dataclass(item):
                    check_domains(item, f"{key}.{i}.")


def validate_config(conf) -> None:
    """The structured config of a run (FruitsplatConfig) or of the generator (SynthConfig): each field in its
    domain, then the few rules that tie two fields together."""
    check_domains(conf)
    backend = getattr(conf, "backend", None)
    if backend is not None and getattr(backend, "steps", 0) < 1:
        from fruitsplat.backends import registered

        # a backend that trains takes >= 1 step; one whose own default is 0 (the oracle) reads, never trains
        kind = registered().get(backend.name)
        if kind is None or kind.config_type().steps > 0:
            raise ConfigError(f"backend.steps={backend.steps!r}: expected an integer >= 1")
    export = getattr(conf, "export", None)
    if export is not None and export.density_mode.value in ("radius", "alpha") \
            and not open_fraction.check(export.density_threshold):
        raise ConfigError(f"export.density_threshold={export.density_threshold!r}: expected an opacity in (0, 1) "
                          f"with export.density_mode={export.density_mode.value}")
    auto = getattr(getattr(conf, "data", None), "resolution_auto", None)
    if auto is not None and auto.min_long_side > auto.max_long_side:
        raise ConfigError(f"data.resolution_auto.min_long_side={auto.min_long_side} is above "
                          f"data.resolution_auto.max_long_side={auto.max_long_side}")
