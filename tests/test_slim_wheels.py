"""benchmarks/slim_wheels.py: a wheel rewritten without static libraries, headers, docs, test
suites and scikit-image's sample images still installs with pip, offline, and imports; its
RECORD lists exactly the files it still holds, with their original hashes."""

from __future__ import annotations

import base64
import hashlib
import importlib.util
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _slim_module():
    spec = importlib.util.spec_from_file_location("slim_wheels",
                                                  REPO / "benchmarks" / "slim_wheels.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


KEEP = {
    "tinypkg/__init__.py": b"from .core import VALUE\n",
    "tinypkg/core.py": b"VALUE = 42\n",
    "tinypkg/_ext.so": b"\x7fELF not really a library",
    "tinypkg/data/table.csv": b"a,b\n1,2\n",  # data of a package other than skimage.data
    "skimage/__init__.py": b"",
    "skimage/data/__init__.py": b"# the module stays\n",
}
DROP = {
    "tinypkg/tests/__init__.py": b"",
    "tinypkg/tests/test_core.py": b"def test(): pass\n",
    "tinypkg/include/api.h": b"int f(void);\n",
    "include/Eigen/Core": b"// header without a suffix\n",
    "lib64/libbig.a": b"!<arch>\n" + b"\0" * 4096,
    "share/doc/readme.pdf": b"%PDF" + b"\0" * 4096,
    "skimage/data/camera.png": b"\x89PNG" + b"\0" * 4096,
}


def _record_line(name: str, data: bytes) -> str:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"{name},sha256={digest},{len(data)}\n"


def _write_wheel(path: Path) -> dict[str, bytes]:
    files = dict(KEEP) | dict(DROP)
    info = "tinypkg-1.0.dist-info"
    files[f"{info}/METADATA"] = b"Metadata-Version: 2.1\nName: tinypkg\nVersion: 1.0\n"
    files[f"{info}/WHEEL"] = (b"Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\n"
                              b"Tag: py3-none-any\n")
    record = "".join(_record_line(n, d) for n, d in sorted(files.items()))
    files[f"{info}/RECORD"] = (record + f"{info}/RECORD,,\n").encode()
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in files.items():
            zi = zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0))
            zi.external_attr = (0o755 if name.endswith(".so") else 0o644) << 16
            z.writestr(zi, data, compress_type=zipfile.ZIP_DEFLATED)
    return files


def test_a_slimmed_wheel_keeps_its_code_and_installs_offline(tmp_path):
    slim = _slim_module()
    wheel = tmp_path / "tinypkg-1.0-py3-none-any.whl"
    original = _write_wheel(wheel)
    n, before, after = slim.slim_wheel(wheel)
    assert n == len(DROP) and after < before

    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        assert not names & set(DROP)
        for name in KEEP:
            assert z.read(name) == original[name]  # byte for byte
        assert (z.getinfo("tinypkg/_ext.so").external_attr >> 16) & 0o777 == 0o755
        record = z.read("tinypkg-1.0.dist-info/RECORD").decode().splitlines()
    listed = {ln.split(",", 1)[0] for ln in record}
    assert listed == names
    for ln in record:  # the kept entries are the wheel's own lines, hashes unchanged
        name = ln.split(",", 1)[0]
        if not name.endswith("RECORD"):
            assert ln + "\n" == _record_line(name, original[name])

    assert slim.slim_wheel(wheel) == (0, after, after)  # a second pass changes nothing

    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps",
                    "--disable-pip-version-check", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    out = subprocess.run([sys.executable, "-c", "import tinypkg; print(tinypkg.VALUE)"],
                         cwd=tmp_path, env={"PYTHONPATH": str(target)}, check=True,
                         capture_output=True, text=True)
    assert out.stdout.strip() == "42"
    assert not (target / "tinypkg" / "tests").exists()
    assert (target / "tinypkg" / "data" / "table.csv").is_file()


def test_a_file_that_is_not_a_wheel_is_refused_by_name(tmp_path):
    bad = tmp_path / "broken-1.0-py3-none-any.whl"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("broken/__init__.py", "")
    with pytest.raises(ValueError, match="RECORD") as err:
        _slim_module().slim_wheel(bad)
    assert str(bad) in str(err.value)
    assert zipfile.ZipFile(bad).namelist() == ["broken/__init__.py"]  # left as it was
