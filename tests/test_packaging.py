"""The package as users get it: the sdist and the wheel build, and the wheel works installed.

The build runs ``python -m build`` on a copy of the files a clone has (tracked and untracked
files that git does not ignore), without build isolation (setuptools comes from this
environment: the ``test`` extra), so it needs no network. ``build`` makes the sdist first and the
wheel from the unpacked sdist, so a file missing from the sdist fails here too.

The wheel is installed with ``pip install --no-deps`` into a fresh virtual environment that has no
access to this checkout. Its third-party dependencies (torch, numpy, ...) are this environment's:
a ``.pth`` line in the fresh environment appends this environment's site-packages to its
``sys.path``, so they stay importable without reinstalling gigabytes. That path also holds this
checkout's editable install of ehcama, but Python does not run the ``.pth`` hooks of a directory
added that way, and the wheel's own ``ehcama`` comes first on the path; the test checks that the
commands import ehcama from the fresh environment and that every module of ``src/ehcama`` is in
the wheel. The commands run in an empty directory, never in the checkout.
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _tree_copy(dest: Path) -> None:
    """The files a clone of the checkout has (as the working tree has them), without docs/ (the
    package's build does not read it; its result files are large)."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")  # fmt: skip
    for name in filter(None, listed):
        src = ROOT / name
        if name.startswith("docs/") or not src.is_file():  # (a file deleted but not yet staged)
            continue
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest / name)


@pytest.mark.slow
def test_the_wheel_installs_into_a_fresh_environment_and_trains(tmp_path):
    pytest.importorskip("build")
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout (the file list of a clone)")
    source, dist = tmp_path / "source", tmp_path / "dist"
    _tree_copy(source)
    built = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(dist), str(source)],
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    assert built.returncode == 0, (built.stdout + built.stderr)[-4000:]
    (wheel,) = dist.glob("ehcama-*.whl")
    (sdist,) = dist.glob("ehcama-*.tar.gz")
    assert sdist.stat().st_size > 0

    in_wheel = {name for name in zipfile.ZipFile(wheel).namelist() if name.endswith(".py")}
    in_source = {
        p.relative_to(ROOT / "src").as_posix() for p in (ROOT / "src" / "ehcama").rglob("*.py")
    }
    assert in_source <= in_wheel, f"modules missing from the wheel: {sorted(in_source - in_wheel)}"
    assert any(name.endswith("licenses/LICENSE") for name in zipfile.ZipFile(wheel).namelist())

    venv = tmp_path / "venv"
    subprocess.run(
        [sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120
    )
    bin_dir = venv / ("Scripts" if os.name == "nt" else "bin")
    python = bin_dir / "python"
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    ours = [p for p in {*site.getsitepackages(), sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
            if Path(p).is_dir()]  # fmt: skip
    (Path(purelib) / "_ehcama_test_deps.pth").write_text("".join(f"{p}\n" for p in sorted(ours)))
    installed = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
                                "--quiet", str(wheel)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert installed.returncode == 0, (installed.stdout + installed.stderr)[-4000:]

    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PATH"] = os.pathsep.join([str(bin_dir), env.get("PATH", "")])

    def run(*args: str, timeout: float = 300) -> str:
        done = subprocess.run(
            list(args), cwd=work, env=env, capture_output=True, text=True, timeout=timeout
        )
        assert done.returncode == 0, (
            f"{args}: exit {done.returncode}\n{(done.stdout + done.stderr)[-4000:]}"
        )
        return done.stdout

    where = run(
        str(python),
        "-c",
        "import ehcama, importlib.metadata as m; print(ehcama.__file__); print(m.version('ehcama'))",
    )
    module_file, version = where.split()
    assert Path(module_file).resolve().is_relative_to(venv.resolve()), (
        f"ehcama imported from {module_file}, not the wheel"
    )
    ehcama = str(bin_dir / "ehcama")
    assert run(ehcama, "--version").strip() == f"ehcama, version {version}"
    methods = run(ehcama, "methods")
    assert all(name in methods for name in ("ehcama", "dhcama", "sac", "maddpg", "variant-b"))
    out = run(ehcama, "train", "--preset", "smoke", "--out", str(work / "run"), "--no-progress")
    assert "run directory:" in out
    for name in (
        "config.json",
        "eval.json",
        "eval.md",
        "metrics.csv",
        "policy.pt",
        "checkpoints/last.pt",
        "learning_curve.png",
    ):
        assert (work / "run" / name).is_file(), name
