"""Can the onboard runtime be installed on an arm64 board? Every runtime dependency as a wheel.

    python benchmarks/arm64_install.py [--python 3.11,3.12] [--keep DIR]

The runtime (``pew-nav run``: onnxruntime, numpy, eclipse-zenoh and the base dependencies of
``pyproject.toml``, plus the ``runtime`` extra) must install on a small arm64 computer without
building anything. For each Python version this asks pip to resolve those requirements, at the
versions installed here (the versions the tests ran with), for ``manylinux aarch64`` wheels only
(``--only-binary=:all:``, dependencies included) and prints the wheel it found for each, or the
requirement that has none. Exit status 1 if any requirement fails. It needs the package index and
downloads the wheels into a temporary folder (``--keep DIR`` keeps them, e.g. to copy to a board
with no network). It does not run anything for arm64: that needs an arm64 machine or an emulator.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import re
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# manylinux tags an arm64 board's pip accepts (glibc 2.17 and 2.28: Debian 10+, Ubuntu 20.04+).
PLATFORMS = ("manylinux2014_aarch64", "manylinux_2_17_aarch64", "manylinux_2_28_aarch64")


def runtime_requirements(pyproject: Path = ROOT / "pyproject.toml") -> list[str]:
    """The runtime's requirements, each pinned to the version installed in this environment."""
    project = tomllib.loads(pyproject.read_text())["project"]
    wanted = [*project["dependencies"], *project["optional-dependencies"].get("runtime", [])]
    pinned = []
    for requirement in wanted:
        name = re.match(r"[A-Za-z0-9_.-]+", requirement.strip())
        if name is None:
            raise ValueError(f"cannot read the requirement {requirement!r}")
        try:
            pinned.append(f"{name.group(0)}=={importlib.metadata.version(name.group(0))}")
        except importlib.metadata.PackageNotFoundError:
            pinned.append(requirement)  # not installed here: the range as written
    return pinned


def download(requirements: list[str], python: str, dest: Path) -> tuple[bool, str]:
    """pip's verdict for ``requirements`` as aarch64 wheels for ``python``: (ok, its output)."""
    platforms = [arg for tag in PLATFORMS for arg in ("--platform", tag)]
    cmd = [
        sys.executable, "-m", "pip", "download", "--disable-pip-version-check", "--dest", str(dest),
        "--only-binary=:all:", "--python-version", python, "--implementation", "cp", *platforms,
        *requirements,
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    return done.returncode == 0, done.stdout + done.stderr


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--python", default="3.11,3.12", help="comma-separated versions")
    parser.add_argument("--keep", type=Path, help="keep the wheels in this folder")
    args = parser.parse_args(argv)
    requirements = runtime_requirements()
    print("runtime requirements (as installed here):", " ".join(requirements))
    failed = False
    for python in args.python.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            dest = args.keep / f"py{python}" if args.keep else Path(tmp)
            dest.mkdir(parents=True, exist_ok=True)
            ok, output = download(requirements, python, dest)
            wheels = sorted(p.name for p in dest.glob("*.whl"))
            print(f"\nPython {python}, manylinux aarch64: {'OK' if ok else 'FAILED'}")
            for wheel in wheels:
                print(f"  {wheel}")
            if not ok:
                failed = True
                errors = [line for line in output.splitlines() if "ERROR" in line]
                print("\n".join(f"  {line}" for line in errors[-5:]) or output[-2000:])
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
