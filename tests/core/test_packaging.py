"""drivers/, recorders/, datasets/, analysis/ import as rehabdata.* from the editable install and
from a wheel installed into a fresh venv, and the wheel has no top-level copies of them."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SUBPACKAGES = ("drivers", "recorders", "datasets", "analysis")


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_editable_install_maps_subpackages(name):
    spec = importlib.util.find_spec(f"rehabdata.{name}")
    assert spec is not None and spec.origin is not None
    assert Path(spec.origin).resolve() == (ROOT / name / "__init__.py").resolve()


@pytest.mark.slow
def test_wheel_in_fresh_venv(tmp_path):
    dist = tmp_path / "dist"
    res = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(dist), str(ROOT)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    wheels = list(dist.glob("rehabdata-*.whl"))
    assert len(wheels) == 1
    names = zipfile.ZipFile(wheels[0]).namelist()
    tops = {n.split("/")[0] for n in names}
    for name in SUBPACKAGES:
        assert name not in tops, f"top-level {name}/ in the wheel"
        assert f"rehabdata/{name}/__init__.py" in names
    assert not {"tests", "benchmarks"} & tops

    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True, system_site_packages=False).create(env_dir)
    py = env_dir / "bin" / "python"
    res = subprocess.run(
        [str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheels[0])],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    probe = (
        "import importlib.util, json, os\n"
        "root = os.path.dirname(importlib.util.find_spec('rehabdata').origin)\n"
        "out = {'root': root}\n"
        f"for n in {SUBPACKAGES!r}:\n"
        "    s = importlib.util.find_spec('rehabdata.' + n)\n"
        "    out[n] = s.origin if s else None\n"
        "    out['top_' + n] = importlib.util.find_spec(n) is not None\n"
        "print(json.dumps(out))\n"
    )
    res = subprocess.run(
        [str(py), "-I", "-c", probe], capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    assert res.returncode == 0, res.stderr
    import json

    out = json.loads(res.stdout)
    root = Path(out["root"])
    assert "site-packages" in root.parts
    for name in SUBPACKAGES:
        assert out[name] is not None, name
        assert Path(out[name]).parent == root / name
        assert not out["top_" + name]
