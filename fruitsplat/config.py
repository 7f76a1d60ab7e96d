"""Structured configs: typed dataclasses behind conf/*.yaml, so a bad key or type fails when Hydra starts."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from enum import Enum
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from fruitsplat.backends import registered
from fruitsplat.count.config import CountConfig, FruitConfig
from fruitsplat.domains import at_least, device_name, knob, non_negative, random_seed, zero_or_at_least
from fruitsplat.export import ExportConfig
from fruitsplat.io.config import ColmapDataConfig, DataConfig, SyntheticDataConfig
from fruitsplat.row.config import RowConfig
from fruitsplat.segment.config import SEGMENTERS
from fruitsplat.synth.config import CameraParams, RenderParams, SceneParams


class StopAfter(str, Enum):
    data = "data"
    segment = "segment"  # load the data, compute (and cache) the masks, report them, stop


@dataclass
class FruitsplatConfig:
    data: DataConfig = MISSING
    scene: SceneParams = MISSING  # synthetic scene preset (used by data=synthetic)
    cameras: CameraParams = MISSING
    render: RenderParams = MISSING
    fruit: FruitConfig = MISSING  # counting template and size (null radius: from data or estimated)
    count: CountConfig = MISSING
    export: ExportConfig = MISSING
    backend: Any = MISSING  # a backend config (conf/backend/*.yaml: NerfConfig, ...); its schema types it
    segment: Any = MISSING  # a segmenter config (conf/segment/*.yaml): where the fruit masks come from
    row: RowConfig = field(default_factory=RowConfig)  # orchard rows (fruitsplat-row): layout hints, the tree a job fits
    device: str = knob("auto", device_name)  # auto | cpu | cuda | cuda:N
    # every n-th view is held out of training for PSNR / fruit IoU (0: none)
    holdout_every: int = knob(10, zero_or_at_least(2)("0 (no held-out views) or an integer >= 2 (1 would hold out "
                                                      "every view, leaving none to train on)"))
    reuse: bool = True  # reuse a finished fit of the same data + backend config (and resume an interrupted one)
    cache_dir: str = "~/.cache/fruitsplat"  # the root of every cache: fits/, synthetic/, segmenters/
    fit_cache_dir: str = "~/.cache/fruitsplat/fits"  # where finished fits are kept ('' : no cache)
    record: bool = True  # write run.rrd (rerun); false never imports rerun
    record_images: int = knob(4, at_least(0))  # camera images shown in the recording
    stop_after: Optional[StopAfter] = None  # data | segment: stop after that stage, printing its summary
    threads: int = knob(0, at_least(0)("an integer >= 0 (0: torch's default)"))  # torch CPU threads, set once per run
    seed: int = knob(0, random_seed)  # every stage's seed follows it (conf/*: `seed: ${seed}`)
    # how long to wait for another job's lock on a cache entry (0: forever)
    lock_wait_s: float = knob(3 * 3600.0, non_negative("seconds >= 0 (0: wait without end)"))


@dataclass
class SynthConfig:
    """`fruitsplat-synth`: generate one synthetic dataset into `out`."""

    scene: SceneParams = MISSING
    cameras: CameraParams = MISSING
    render: RenderParams = MISSING
    out: str = MISSING
    overwrite: bool = False
    # how long to wait for another job making the same dataset (0: forever)
    lock_wait_s: float = knob(3 * 3600.0, non_negative("seconds >= 0 (0: wait without end)"))


def conf_dir() -> Path:
    """conf/ of a source checkout (editable install) or the copy shipped inside the wheel."""
    here = Path(__file__).resolve().parent
    for candidate in (here.parent / "conf", here / "conf"):
        if (candidate / "config.yaml").is_file():
            return candidate
    raise FileNotFoundError(f"fruitsplat: no conf/config.yaml next to {here}; reinstall the package")


def register_configs() -> None:
    """Schemas that the yaml files in conf/ extend (see their `defaults` lists)."""
    cs = ConfigStore.instance()
    cs.store(name="fruitsplat_schema", node=FruitsplatConfig)
    cs.store(group="data", name="folder_schema", node=DataConfig)
    cs.store(group="data", name="colmap_schema", node=ColmapDataConfig)
    cs.store(group="data", name="synthetic_schema", node=SyntheticDataConfig)
    cs.store(group="scene", name="scene_schema", node=SceneParams)
    cs.store(group="cameras", name="cameras_schema", node=CameraParams)
    cs.store(group="render", name="render_schema", node=RenderParams)
    cs.store(name="synth_schema", node=SynthConfig)
    cs.store(group="fruit", name="fruit_schema", node=FruitConfig)
    cs.store(group="count", name="count_schema", node=CountConfig)
    cs.store(group="export", name="export_schema", node=ExportConfig)
    for name, backend in registered().items():
        cs.store(group="backend", name=f"{name}_schema", node=backend.config_type)
    for name, node in SEGMENTERS.items():
        cs.store(group="segment", name=f"{name}_schema", node=node)


def compose(config_name: str = "config", overrides: list[str] | None = None, typed: bool = True):
    """The typed config object Hydra would build for `config_name` (config | synth) with these overrides,
    for notebooks, tests and scripts that call the stages without the command line (`typed=False`: the
    DictConfig Hydra hands the entry point)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from omegaconf import OmegaConf

    register_configs()
    with initialize_config_dir(str(conf_dir()), version_base=None):
        cfg = hydra_compose(config_name, overrides=list(overrides or []))
    return OmegaConf.to_object(cfg) if typed else cfg
