"""Optional dependencies: the core imports without them, and a missing one names its extra."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from arthrosplat.errors import ArthrosplatError
from arthrosplat.extras import EXTRAS, optional_imports

SRC = Path(__file__).resolve().parents[1] / "src"


def _pyproject_extras() -> dict[str, set[str]]:
    import tomllib

    data = tomllib.loads((SRC.parent / "pyproject.toml").read_text(encoding="utf-8"))
    extras = data["project"]["optional-dependencies"]
    names = {}
    for extra, requirements in extras.items():
        names[extra] = {r.split(">")[0].split("=")[0].split("[")[0].strip().lower() for r in requirements}
    return names


def test_every_extra_named_in_errors_installs_its_package() -> None:
    extras = _pyproject_extras()
    for module, (distribution, extra) in EXTRAS.items():
        assert distribution.lower() in extras[extra], f"{module}: {distribution} is not in [{extra}]"


def test_missing_optional_module_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "viser", None)  # `import viser` now raises ModuleNotFoundError
    with pytest.raises(ArthrosplatError, match=r"the viewer needs .*viser.*pip install 'arthrosplat\[viewer\]'"):
        with optional_imports("the viewer"):
            import viser  # noqa: F401


def test_other_missing_modules_stay_import_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "numpy_but_misspelt", None)
    with pytest.raises(ModuleNotFoundError):
        with optional_imports("nothing"):
            import numpy_but_misspelt  # noqa: F401


def test_cli_names_the_extra_for_an_unwrapped_import(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import arthrosplat.phantom.cli as phantom_cli
    from arthrosplat.cli import main

    def run(args):  # an optional import outside any `optional_imports` block, as phantom's are
        import skimage.measure  # noqa: F401

    monkeypatch.setitem(sys.modules, "skimage", None)
    monkeypatch.setitem(sys.modules, "skimage.measure", None)
    monkeypatch.setattr(phantom_cli, "run", run)
    assert main(["phantom", "out"]) == 2
    err = capsys.readouterr().err
    assert "scikit-image" in err and "pip install 'arthrosplat[eval]'" in err and "Traceback" not in err


def test_core_imports_without_any_extra(tmp_path: Path) -> None:
    """Every module of the package imports, and the CLI builds, with all extras made unimportable."""
    script = textwrap.dedent(f"""
        import importlib, importlib.abc, pkgutil, sys
        BLOCKED = {sorted(EXTRAS)!r}

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
                return None

        sys.meta_path.insert(0, Block())
        import arthrosplat
        names = [m.name for m in pkgutil.walk_packages(arthrosplat.__path__, "arthrosplat.")
                 if not m.name.endswith("__main__")]
        for name in names:
            importlib.import_module(name)
        from arthrosplat.cli import build_parser
        build_parser()
        print(len(names))
    """)
    result = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=240,
        env={**os.environ, "PYTHONPATH": str(SRC)},
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert int(result.stdout.split()[-1]) > 50
