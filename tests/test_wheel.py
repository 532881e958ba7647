"""The benchmarks are part of the package: built as a wheel and installed outside the checkout, `csaot bench`
runs them from an empty directory (no scripts/, no configs/ there); the scripts/ wrappers still run them."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, (
        f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    )
    return proc.stdout


@pytest.mark.slow
def test_csaot_bench_runs_from_an_installed_wheel_in_an_empty_directory(tmp_path):
    dist, venv, empty = tmp_path / "dist", tmp_path / "venv", tmp_path / "empty"
    empty.mkdir()
    # Built from a copy of what the wheel is made of: setuptools leaves build/ and egg-info where it builds.
    src = tmp_path / "src"
    shutil.copytree(REPO / "csaot_dist", src / "csaot_dist", ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    _run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist), str(src)],
        tmp_path,
    )
    (wheel,) = dist.glob("csaot_dist-*.whl")
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)], tmp_path)
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(venv / "bin" / "python"),
            "install",
            "-q",
            "--no-deps",
            str(wheel),
        ],
        tmp_path,
    )
    # The dependencies (torch, ray, ...) come from this environment's site-packages, added as a plain path: its
    # .pth files (among them the editable install of the checkout) are not processed, so csaot_dist is the wheel's.
    site = Path(sysconfig.get_paths()["purelib"])
    new_site = next((venv / "lib").glob("python3*/site-packages"))
    (new_site / "deps.pth").write_text(f"{site}\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    python, csaot = str(venv / "bin" / "python"), str(venv / "bin" / "csaot")

    where = _run([python, "-c", "import csaot_dist; print(csaot_dist.__file__)"], empty, env)
    assert Path(where.strip()).is_relative_to(venv), where
    smoke = (
        "from csaot_dist.bench.common import smoke_config; from csaot_dist.config import load_config; "
        "print(load_config(smoke_config()).tracking.experiment)"
    )
    assert _run([python, "-c", smoke], empty, env).strip() == "smoke"  # the default config of the system benches ships
    out = _run(
        [csaot, "bench", "env", "--steps", "20", "--procs", "1", "--frame", "32", "32", "--physics", "kinematic"],
        empty,
        env,
    )
    assert "map SingleTurn, frame 32x32" in out and "steps/s" in out
    assert "--envs-per-worker" in _run([csaot, "bench", "train", "--help"], empty, env)
    assert "--seeds" in _run([csaot, "ablations", "--help"], empty, env)
    assert list(empty.iterdir()) == []  # the benches wrote nothing into the directory they ran in


def test_the_scripts_wrappers_run_the_package_benchmarks():
    out = _run([sys.executable, str(REPO / "scripts" / "bench_train.py"), "--help"], REPO)
    assert out.startswith("usage: csaot bench train") and "--variants" in out
