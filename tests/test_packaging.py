import pytest

tomllib = pytest.importorskip("tomllib")  # Python 3.11+
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "fruitsplat").rglob("__init__.py")}
    assert found | {"fruitsplat.conf"} == listed


def test_conf_dir_is_found():
    from fruitsplat.config import conf_dir

    assert (conf_dir() / "config.yaml").is_file()
    assert (conf_dir() / "data" / "folder.yaml").is_file()


def test_every_c_source_ships_as_package_data():
    """fruitsplat/backends/kernels compiles its .c files on first use: a wheel without it would fall back to the slow path everywhere."""
    from fnmatch import fnmatch

    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    sources = list((ROOT / "fruitsplat").rglob("*.c"))
    assert sources
    for src in sources:
        package = ".".join(src.parent.relative_to(ROOT).parts)
        assert any(fnmatch(src.name, pattern) for pattern in data.get(package, [])), src
