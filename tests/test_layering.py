"""The import rules of docs/architecture.md, checked over the source tree with ``ast``.

- ``core`` never imports ``sim`` or ``console``: the pipeline runs without the simulator or the UI.
- ``sim`` never imports ``console``.
- The three stages (``core.perception``, ``core.planning``, ``core.control``) never import each
  other, nor ``core.autonomy`` (which composes them) or ``core.io`` (files, threads, sockets).
- The console session's collaborators never import its loop (``console.session.loop``): the
  loop owns them and hands them what they need; they do not call back.

Every import counts, at module level or inside a function, absolute or relative.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "sim", "console")
STAGES = ("core.perception", "core.planning", "core.control")


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, root: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    name = _module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            found.append((node.lineno, target))
            # `from core import perception` imports core.perception too.
            found.extend((node.lineno, f"{target}.{alias.name}") for alias in node.names)
    return found


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _rule_broken(importer: str, imported: str) -> str | None:
    if _within(importer, "core") and (_within(imported, "sim") or _within(imported, "console")):
        return "core never imports sim or console"
    if _within(importer, "sim") and _within(imported, "console"):
        return "sim never imports console"
    if (
        _within(importer, "console.session")
        and importer not in ("console.session", "console.session.loop")
        and _within(imported, "console.session.loop")
    ):
        return "the session's collaborators never import its loop"
    for stage in STAGES:
        if not _within(importer, stage):
            continue
        for other in (*STAGES, "core.autonomy", "core.io"):
            if other != stage and _within(imported, other):
                return f"{stage} never imports {other}"
    return None


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def violations(sources: list[Path], root: Path = ROOT) -> list[str]:
    found = []
    for path in sources:
        importer = _module_name(path, root)
        for line, imported in _imports(path, root):
            why = _rule_broken(importer, imported)
            if why:
                found.append(f"{path.relative_to(root)}:{line}: imports {imported} ({why})")
    return found


def test_the_source_tree_keeps_the_import_rules():
    sources = _sources()
    assert len(sources) > 50, "the source tree was not found"
    assert violations(sources) == []


@pytest.mark.parametrize(
    ("importer", "imported", "broken"),
    [
        ("core.autonomy", "sim.world", True),
        ("core.io.replay", "console.session", True),
        ("sim.runner", "console.cli", True),
        ("core.perception.pipeline", "core.planning.occupancy", True),
        ("core.planning.ego", "core.perception", True),
        ("core.control.nmpc", "core.autonomy", True),
        ("core.perception.mapping", "core.io.recording", True),
        ("core.autonomy", "core.perception.pipeline", False),
        ("core.perception.pipeline", "core.perception.frontier", False),
        ("console.session", "sim.scenario", False),
        ("core.planning.bspline", "core.types", False),
        ("console.session.replay", "console.session.loop", True),
        ("console.session.loop", "console.session.replay", False),
    ],
)
def test_the_rules_tell_a_broken_import(importer, imported, broken):
    assert (_rule_broken(importer, imported) is not None) == broken


def test_relative_and_nested_imports_are_seen(tmp_path):
    pkg = tmp_path / "core" / "perception"
    pkg.mkdir(parents=True)
    src = pkg / "probe.py"
    src.write_text("def f():\n    from ..planning import occupancy\n    import sim.world\n", encoding="utf-8")
    found = violations([src], tmp_path)
    assert any("core.planning" in f for f in found)
    assert any("sim.world" in f for f in found)
