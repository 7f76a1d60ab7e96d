import builtins
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from fruitsplat.deps import LIBUSB, open3d
from fruitsplat.errors import FruitsplatError


def test_broken_open3d_install_names_the_fix(monkeypatch):
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "open3d":  # what the loader raises when a linked library is missing
            raise ImportError(f"{LIBUSB}: cannot open shared object file: No such file or directory")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(FruitsplatError, match=r"open3d could not be loaded .*apt-get install -y libusb-1.0-0"):
        open3d()


def test_open3d_loads():
    assert hasattr(open3d(), "t")


def system_libusb() -> Path | None:
    out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True).stdout
    for line in out.splitlines():
        if line.strip().startswith(LIBUSB) and "x86-64" in line:
            return Path(line.split("=>")[-1].strip()).resolve()
    return None


def test_open3d_imports_on_a_machine_without_the_system_libusb():
    """The system library is hidden in a private mount namespace (a bind mount of /dev/null over it): there a plain
    `import open3d` fails as on a slim Debian image, and `import fruitsplat` first makes it work."""
    lib = system_libusb()
    if lib is None or shutil.which("unshare") is None:
        pytest.skip("no system libusb to hide, or no unshare")
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("unshare -m needs privileges this machine does not give")

    def hidden(code: str) -> subprocess.CompletedProcess:
        return subprocess.run(["unshare", "-m", "sh", "-c", f"mount --bind /dev/null {lib} && "
                               f"exec {sys.executable} -c '{code}'"], capture_output=True, text=True, timeout=120)

    bare = hidden("import open3d")
    assert bare.returncode != 0 and "libusb" in bare.stderr  # the library really is gone
    ours = hidden("import fruitsplat; from fruitsplat.deps import open3d; print(open3d().__version__)")
    assert ours.returncode == 0, ours.stderr[-2000:]
    assert "libusb_package" in hidden("import fruitsplat, ctypes; from fruitsplat.deps import preload_libusb; "
                                      "print(preload_libusb())").stdout
