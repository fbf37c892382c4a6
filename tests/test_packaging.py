"""Packaging: the explicit package list in pyproject.toml covers every facemorph subpackage."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "facemorph").rglob("__init__.py")
             if "data" not in p.parts}
    assert found <= listed, sorted(found - listed)
    assert "facemorph_studio" in listed


def test_the_wheel_installs_and_runs_without_a_checkout(tmp_path):
    """python -m build makes a wheel and an sdist without a deprecation warning of ours; the wheel,
    installed in a clean venv, builds the models and runs the demo from a folder with no checkout."""
    import os
    import shutil
    import subprocess
    import sys
    import venv

    # build from a copy: a build writes build/ and *.egg-info beside the sources
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv*", "node_modules", ".cache", "__pycache__", "*.egg-info", "build", "dist", "facemorph-demo"))
    dist = tmp_path / "dist"
    built = subprocess.run([sys.executable, "-m", "build", "--outdir", str(dist), str(source)], capture_output=True,
                           text=True, timeout=600)
    assert built.returncode == 0, built.stderr[-3000:]
    log = built.stdout + built.stderr
    assert "deprecat" not in log.lower() and "absent from the packages" not in log, log[-3000:]
    wheel = next(dist.glob("facemorph_capture-*.whl"))
    assert next(dist.glob("facemorph_capture-*.tar.gz"))
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    install = subprocess.run([str(py), "-m", "pip", "install", "--quiet", str(wheel)], capture_output=True, text=True,
                             timeout=1200)
    assert install.returncode == 0, install.stderr[-3000:]
    assert "deprecat" not in install.stderr.lower(), install.stderr[-3000:]
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["FACEMORPH_MODEL_DIR"] = str(tmp_path / "models")
    exe = env_dir / "bin" / "facemorph"
    for args in (["models"], ["demo", "-o", "out"]):
        out = subprocess.run([str(exe), *args], cwd=run_dir, env=env, capture_output=True, text=True, timeout=900)
        assert out.returncode == 0, (args, out.stderr[-3000:])
    where = subprocess.run([str(py), "-c", "import facemorph; print(facemorph.__file__)"], cwd=run_dir, env=env,
                           capture_output=True, text=True)
    assert str(env_dir) in where.stdout  # the installed package, not a checkout
    assert (run_dir / "out" / "demo.glb").stat().st_size > 0 and (run_dir / "out" / "shapes.png").exists()
