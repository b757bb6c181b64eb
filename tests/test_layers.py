"""The import-linter contracts in pyproject.toml catch an arrow that points the wrong way.

``make test`` runs ``lint-imports`` on the tree as it is; this test shows that the contracts
would fail it: in a copy of the packages, three imports that break the layers are added and
``lint-imports`` must name each one.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("wormcore", "controller", "learning", "sim")
#: (module file, the import added to it, the arrow lint-imports must report)
WRONG_WAYS = (
    ("wormcore/errors.py", "import controller.daemon.runtime", "wormcore.errors -> controller"),
    ("sim/robot.py", "import controller.bus.bus", "sim.robot -> controller.bus.bus"),
    ("controller/daemon/runtime.py", "import sim.robot", "controller.daemon.runtime -> sim.robot"),
    ("controller/robot/health.py", "import controller.daemon.server", "controller.robot.health"),
)


def _lint_imports() -> Path:
    found = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if found is None:
        pytest.fail("lint-imports is not installed: pip install -e '.[test]'")
    return Path(found)


@pytest.mark.timeout(120)
def test_the_contracts_fail_on_imports_against_the_layers(tmp_path: Path) -> None:
    for package in PACKAGES:
        shutil.copytree(
            ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    for relative, line, _arrow in WRONG_WAYS:
        path = tmp_path / relative
        path.write_text(path.read_text() + f"\n{line}  # against the layers\n")
    result = subprocess.run(
        [str(_lint_imports()), "--no-cache"],
        cwd=tmp_path,
        env=os.environ | {"PYTHONPATH": str(tmp_path)},
        capture_output=True,
        text=True,
        timeout=110,
        check=False,
    )
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    for _relative, _line, arrow in WRONG_WAYS:
        assert arrow in output, f"lint-imports did not report {arrow}:\n{output}"
