"""Config fields declared with their domain: `knob(default, domain)` -> a dataclass field that `validate` checks.

A value outside its domain would spin for minutes, end in a traceback deep inside a library or silently count
nothing; declaring the domain beside the default means a field cannot be added or renamed without one (a test
walks every schema). Domains are what a key can mean (a length, a fraction, a count of steps), not tunings.
"""

from __future__ import annotations

import math
import re
from dataclasses import MISSING, dataclass, field
from typing import Any, Callable, Optional

DOMAIN = "domain"  # the dataclass field metadata key that holds a field's Domain


@dataclass(frozen=True)
class Domain:
    """The values a field takes: `check(value)` is True inside it; `expected` says it in words for the error."""

    check: Callable[[Any], bool]
    expected: str
    optional: bool = False  # null is allowed (it means "unknown" or "derive it")
    items: Optional["Domain"] = None  # the domain of each item, for a list

    def __call__(self, expected: str) -> "Domain":
        """The same domain described in the field's own words (its unit, what 0 means)."""
        return Domain(self.check, expected, self.optional, self.items)


def knob(default: Any = MISSING, domain: Domain | None = None, *, factory: Callable[[], Any] | None = None,
         items: Domain | None = None, optional: bool = False) -> Any:
    """A dataclass field with its domain. A default of None (or optional=True) lets null through; `items` checks
    each item of a list; `factory` gives a mutable default."""
    assert domain is not None or items is not None, "a knob needs a domain or an item domain"
    domain = domain or Domain(lambda v: isinstance(v, (list, tuple)), "a list")
    domain = Domain(domain.check, domain.expected, optional or default is None, items or domain.items)
    if factory is not None:
        return field(default_factory=factory, metadata={DOMAIN: domain})
    return field(default=default, metadata={DOMAIN: domain})


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _integer(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


finite = Domain(_number, "a finite number")
positive = Domain(lambda v: _number(v) and v > 0, "a number > 0")
non_negative = Domain(lambda v: _number(v) and v >= 0, "a number >= 0")
fraction = Domain(lambda v: _number(v) and 0 <= v <= 1, "a fraction in [0, 1]")
open_fraction = Domain(lambda v: _number(v) and 0 < v < 1, "a fraction in (0, 1)")
learning_rate = positive("a learning rate > 0")
random_seed = Domain(lambda v: _integer(v) and v >= 0, "an integer >= 0")


def at_least(n: int) -> Domain:
    return Domain(lambda v: _integer(v) and v >= n, f"an integer >= {n}")


def int_between(lo: int, hi: int) -> Domain:
    return Domain(lambda v: _integer(v) and lo <= v <= hi, f"an integer in [{lo}, {hi}]")


def between(lo: float, hi: float) -> Domain:
    return Domain(lambda v: _number(v) and lo <= v <= hi, f"a number in [{lo}, {hi}]")


def zero_or_at_least(n: int) -> Domain:
    return Domain(lambda v: _integer(v) and (v == 0 or v >= n), f"0 or an integer >= {n}")


def fraction_below_one(expected: str) -> Domain:
    return Domain(lambda v: _number(v) and 0 <= v < 1, expected)


def fraction_above_zero(expected: str) -> Domain:
    return Domain(lambda v: _number(v) and 0 < v <= 1, expected)


device_name = Domain(lambda v: isinstance(v, str) and re.fullmatch(r"auto|cpu|mps|cuda(:\d+)?", v) is not None,
                "auto, cpu, cuda, cuda:N or mps")


def _roi(v) -> bool:
    if not isinstance(v, (list, tuple)) or len(v) != 6 or not all(_number(x) for x in v):
        return False
    return all(hi > lo for lo, hi in zip(v[:3], v[3:]))


roi_box = Domain(_roi, "[xmin, ymin, zmin, xmax, ymax, zmax] with each max > its min (a box of positive volume)")


def _resolution(v) -> bool:
    if isinstance(v, str):
        return v == "auto" or (v.isdigit() and int(v) >= 16)
    return _integer(v) and v >= 16


long_side = Domain(_resolution, "a long side in pixels >= 16, auto, or null")


def list_of(n: int, item: Domain, expected: str) -> Domain:
    """A list of exactly n items, each in `item`."""
    return Domain(lambda v: isinstance(v, (list, tuple)) and len(v) == n and all(item.check(x) for x in v),
                  expected, items=item)
