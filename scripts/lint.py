"""Static checks run by scripts/run_tests.sh (and so by CI): ruff lint, ruff format, import contracts.

The import contracts (pyproject.toml [tool.importlinter]) are checked by import-linter on a copy
of the sources laid out as the installed `continuum_bench` package: the repository maps each
top-level folder to a subpackage (pyproject.toml [tool.setuptools] package-dir), which
import-linter cannot follow by itself.

Usage: python scripts/lint.py [--fix]   (--fix: apply ruff's fixes and formatting instead of checking)
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib


ROOT = Path(__file__).resolve().parent.parent


def run(cmd: list[str], **kwargs) -> int:
    print("+", " ".join(cmd), flush=True)
    return subprocess.call(cmd, cwd=ROOT, **kwargs)


def package_tree(dest: Path) -> None:
    """Copy every mapped package's .py files to dest/<dotted path as folders>."""
    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    for package, folder in mapping.items():
        target = dest.joinpath(*package.split("."))
        target.mkdir(parents=True, exist_ok=True)
        for src in (ROOT / folder).glob("*.py"):
            shutil.copy2(src, target / src.name)


def main(argv: list[str]) -> int:
    fix = "--fix" in argv
    bindir = Path(sys.executable).parent
    ruff = str(bindir / "ruff")
    failed = 0
    if fix:
        failed |= run([ruff, "check", "--fix", "."])
        failed |= run([ruff, "format", "."])
    else:
        failed |= run([ruff, "check", "."])
        failed |= run([ruff, "format", "--check", "."])
    with tempfile.TemporaryDirectory() as tmp:
        package_tree(Path(tmp))
        env = {**os.environ, "PYTHONPATH": tmp}
        failed |= run([str(bindir / "lint-imports"), str(ROOT / "pyproject.toml")], env=env)
    if failed:
        print(
            "lint failed: run `python scripts/lint.py --fix` for the formatting and fixable findings, "
            "fix the rest by hand",
            file=sys.stderr,
        )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
