"""Every YAML file under conf/ composes into its typed config, and what it names can be built from it."""

from pathlib import Path

import pytest

from fruitsplat.config import conf_dir
from fruitsplat.config import compose
from fruitsplat.validate import validate_config

CONF = Path(conf_dir())
GROUPS = sorted(p.name for p in CONF.iterdir() if p.is_dir() and p.name != "experiment")
NEEDS = {"data": ["data.path=/nonexistent"]}  # a required key without a default


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in options(g)])
def test_every_option_of_every_group_composes(group, option):
    from fruitsplat.backends import make_backend
    from fruitsplat.segment.stage import make_segmenter

    conf = compose("config", [f"{group}={option}", *NEEDS.get(group, [])])
    validate_config(conf)  # every shipped option is inside its keys' domains
    node = getattr(conf, group)
    assert type(node).__name__ != "DictConfig", f"{group}={option} was not typed by a schema"
    if group == "backend":
        backend = make_backend(node, "cpu")
        assert backend.name == node.name and backend.cfg is node
    if group == "segment" and option == "color":  # the others read files, need training data or downloaded weights
        assert make_segmenter(node, conf.fruit) is not None


@pytest.mark.parametrize("experiment", sorted(p.stem for p in (CONF / "experiment").glob("*.yaml")))
def test_every_experiment_composes(experiment):
    validate_config(compose("config", [f"+experiment={experiment}"]))


def test_the_synth_config_composes():
    conf = compose("synth", ["out=/nonexistent"])
    validate_config(conf)
    assert conf.out == "/nonexistent"


def test_presets_hold_only_what_differs_from_the_defaults():
    """One source of truth: a YAML built on a schema restates none of its dataclass defaults (beyond the keys
    that say what it is), so the two cannot drift apart."""
    import yaml
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from fruitsplat.config import register_configs

    register_configs()
    checked = 0
    for group in GROUPS:
        for option in options(group):
            raw = yaml.safe_load((CONF / group / f"{option}.yaml").read_text()) or {}
            parents = raw.get("defaults", [])
            if not (len(parents) == 1 and str(parents[0]).endswith("_schema")):
                continue  # built on another preset (e.g. splat_big on splat): its keys are what differs
            node = ConfigStore.instance().load(f"{group}/{parents[0]}.yaml").node
            default = OmegaConf.to_container(node)
            restated = {k for k, v in raw.items()
                        if k not in ("defaults", "name", "kind", "preset") and k in default and default[k] == v}
            assert not restated, f"conf/{group}/{option}.yaml restates defaults: {sorted(restated)}"
            checked += 1
    assert checked >= 15


def test_the_row_config_composes_with_the_same_groups_and_a_row_scene():
    conf = compose("row")
    validate_config(conf)
    assert conf.scene.row.trees > 0 and conf.cameras.placement.value == "row_walk"
    assert conf.row.tree is None and conf.row.layout is None  # set per job by fruitsplat-row, never by default
