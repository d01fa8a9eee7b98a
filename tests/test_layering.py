"""The package's floors: a module imports only from its own floor or a lower one (STYLE: envs own the world,
models the learned parts, control the controller; evaluation and deploy sit on top; the root keeps what
every layer uses; its application modules, intent data, the locomotion benchmark and tuning, compose the others
and sit on top). Imports under `if TYPE_CHECKING:` are annotations, not dependencies."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1] / "uasc_jax"
# floor of each part (a top-level module of the package root, or a subpackage)
BASE = {"config", "constants", "numerics", "cache", "cli", "_mjx", "sharding", "rollout", "__init__"}
APPLICATION = {"intent_data", "loco_eval", "tuning"}  # root modules that compose the layers (data, benchmarks, tuning)
FLOORS = {"base": 0, "envs": 1, "models": 2, "control": 3, "evaluation": 4, "deploy": 4, "application": 5}


def _part(rel: pathlib.Path) -> str | None:
    """The part of a module path relative to uasc_jax/ (None: a root module of no floor)."""
    if len(rel.parts) > 1:
        return rel.parts[0]
    return "base" if rel.stem in BASE else ("application" if rel.stem in APPLICATION else None)


def _imported_parts(tree) -> set:
    """Parts of uasc_jax that a module imports anywhere, except under `if TYPE_CHECKING:`."""
    skip = set()
    for node in ast.walk(tree):
        test = getattr(node, "test", None)
        if isinstance(node, ast.If) and ((isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
                isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")):
            skip |= {id(n) for b in node.body for n in ast.walk(b)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("uasc_jax"):
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names] if node.module == "uasc_jax" else [node.module]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names if a.name.startswith("uasc_jax")]
        for n in names:
            parts = n.split(".")[1:]
            if parts:
                out.add(_part(pathlib.Path(*parts[:1]) / "x" if parts[0] in FLOORS else pathlib.Path(parts[0] + ".py")))
    return out - {None}


def test_no_module_imports_from_a_higher_floor():
    bad = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        part = _part(rel)
        if part is None or part not in FLOORS:
            continue
        for dep in _imported_parts(ast.parse(path.read_text())):
            if dep in FLOORS and FLOORS[dep] > FLOORS[part]:
                bad.append(f"{rel} ({part}) imports {dep}")
    assert not bad, bad


def test_the_floor_check_sees_an_upward_import_and_ignores_type_checking():
    up = ast.parse("from uasc_jax.control import shared\n")
    assert _imported_parts(up) == {"control"}
    hidden = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from uasc_jax.envs.guidance_env import X\n")
    assert _imported_parts(hidden) == set()
    typing_form = ast.parse("import typing\nif typing.TYPE_CHECKING:\n    from uasc_jax.control import shared\n")
    assert _imported_parts(typing_form) == set()
    assert _imported_parts(ast.parse("from uasc_jax.intent_data import IntentData\n")) == {"application"}
    assert _imported_parts(ast.parse("def f():\n    from uasc_jax.evaluation import stats\n")) == {"evaluation"}


def test_the_floor_check_reads_the_real_imports():
    shared = _imported_parts(ast.parse((ROOT / "control" / "shared.py").read_text()))
    assert {"base", "envs", "models", "control"} <= shared  # config, sensors, the intent net, authority
    assert "envs" not in _imported_parts(ast.parse((ROOT / "rollout.py").read_text()))  # annotations only
    assert "application" not in _imported_parts(ast.parse((ROOT / "models" / "training.py").read_text()))
    assert len([p for p in ROOT.rglob("*.py") if _part(p.relative_to(ROOT)) in FLOORS]) > 30
