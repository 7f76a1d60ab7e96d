import builtins

import pytest

from fruitsplat.deps import open3d
from fruitsplat.errors import FruitsplatError


def test_broken_open3d_install_names_the_fix(monkeypatch):
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "open3d":
            raise OSError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(FruitsplatError, match=r"apt-get install -y libusb-1.0-0"):
        open3d()


def test_open3d_loads():
    assert hasattr(open3d(), "t")
