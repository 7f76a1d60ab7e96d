"""Cascaded fruit counter: FruitCloud + fruit size (given or estimated) -> CountResult (count, centres, clusters)."""

from fruitsplat.count.cascade import CountResult, count_fruit, estimate_radius
from fruitsplat.count.config import CountConfig, Fill, FruitConfig, VolumeMeasure
from fruitsplat.count.templates import Template, make_template

__all__ = ["CountConfig", "CountResult", "Fill", "FruitConfig", "Template", "VolumeMeasure", "count_fruit",
           "estimate_radius", "make_template"]
