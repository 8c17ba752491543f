"""Build hook: the wheel carries the deployable policies of models/ as package data.

Everything else about the package is declared in pyproject.toml. The policies live in the
repository's models/ folder (beside their training states); a regular (non-editable) build
copies the files that offripp/shipped.py lists in DEPLOYABLE into offripp/shipped_models/ of
the build, so an installed wheel finds them. An editable install reads models/ directly.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _deployable() -> tuple[str, ...]:
    # offripp/shipped.py imports nothing of offripp, so it loads without the package's deps.
    spec = importlib.util.spec_from_file_location("_offripp_shipped", ROOT / "offripp" / "shipped.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.DEPLOYABLE


class BuildWithPolicies(build_py):
    """build_py that also copies the shipped policies into the built package."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return  # an editable install reads the checkout's models/ (offripp/shipped.py)
        target = Path(self.build_lib) / "offripp" / "shipped_models"
        copied = 0
        for pattern in _deployable():
            for source in sorted((ROOT / "models").glob(pattern)):
                destination = target / source.relative_to(ROOT / "models")
                destination.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(source, destination)
                copied += 1
        if not copied:
            raise RuntimeError(f"no shipped policies found under {ROOT / 'models'}; the wheel would carry none")


setup(cmdclass={"build_py": BuildWithPolicies})
