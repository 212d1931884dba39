"""The layers are one-directional (DESIGN.md): ``ivlr_gym`` core never imports ``wrappers`` or
``policies`` — not at import time, not at call time — nor its own top package from below; it
names the classes it needs from them by entry-point strings (:mod:`ivlr_gym.entry_points`)."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ivlr_gym import entry_points
from ivlr_gym.evaluation import StressTest
from ivlr_gym.trace import TraceHook

PACKAGE = Path(__file__).resolve().parents[1] / "ivlr_gym"
BENCH_APPS = ("bench", "bench.env", "bench.model", "bench.collect", "bench.lerobot", "bench.train")
APP_MODULES = {f"ivlr_gym.{m}" for m in ("cli", *BENCH_APPS, "experiments")}
"""Application entry points on top of all three packages: the console script, the benchmarks
(all but ``bench.timing`` and ``bench.evaluation``, which are core), and the experiment grid
(which builds its rows' policies through ``cli.load_policy``)."""
UPPER = ("wrappers", "policies")


def _offending_imports(path: Path) -> list[str]:
    """Imports of ``wrappers``/``policies`` or of the bare top package, at any depth."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names = [node.module or ""]
        else:
            continue
        for name in names:
            if name.split(".")[0] in UPPER or name == "ivlr_gym":
                found.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}: {name}")
    return found


def test_core_source_imports_no_upper_layer_and_not_its_top_package():
    modules = [p for p in PACKAGE.rglob("*.py") if _module_name(p) not in APP_MODULES]
    assert len(modules) > 30
    offenders = [hit for p in modules for hit in _offending_imports(p)]
    assert offenders == [], "core imports an upper layer or `ivlr_gym` itself:\n" + "\n".join(offenders)


PROBE = r'''
"""Imported first in the test's interpreter and again in each worker it spawns (the policy's
class lives here): from then on, importing wrappers or policies fails."""
import importlib, pkgutil, sys

import gymnasium as gym


class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("wrappers", "policies"):
            raise ImportError(f"layering test: core imported {name}")


sys.meta_path.insert(0, Block())


class Still:
    """A policy of no upper-layer class."""

    def reset(self, seed=None):
        pass

    def act(self, obs):
        return [0.0] * 7


def make_fake(**kwargs):
    from conftest import FakeSuiteEnv

    return FakeSuiteEnv(success_at=3, max_episode_steps=4)


def main():
    try:
        import wrappers  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("the block does not work")
    import ivlr_gym
    from ivlr_gym.evaluation import EvalConfig, evaluate

    names = [m.name for m in pkgutil.walk_packages(ivlr_gym.__path__, "ivlr_gym.") if m.name not in APP_MODULES]
    for name in names:
        importlib.import_module(name)
    gym.register("LayerProbe-v0", entry_point="layer_probe:make_fake")
    env = gym.make("LayerProbe-v0", disable_env_checker=True)
    cfg = EvalConfig(episodes=2, tasks=[1], progress=False, on_error="record")
    for run in (cfg, EvalConfig.build(cfg, workers=2)):  # in process, then in worker processes
        result = evaluate(Still(), env, config=run)
        assert [(r.success, r.error) for r in result.records] == [(True, None)] * 2, result.records
    assert not [m for m in sys.modules if m.split(".")[0] in ("wrappers", "policies")]
    print("imported", len(names))
'''


def test_core_runs_with_the_upper_layers_blocked(tmp_path):
    (tmp_path / "layer_probe.py").write_text(PROBE.replace("APP_MODULES", repr(sorted(APP_MODULES))))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(PACKAGE.parent / "tests")])}
    out = subprocess.run([sys.executable, "-c", "import layer_probe; layer_probe.main()"], capture_output=True,
                         text=True, cwd=PACKAGE.parent, env=env, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.split()[-1]) > 30


def test_entry_points_name_what_core_expects():
    from wrappers import StressSpec, TraceWrapper

    from conftest import FakeSuiteEnv, ListTraceGenerator

    assert entry_points.load_entry_point(entry_points.TRACE_WRAPPER) is TraceWrapper
    wrapped = TraceWrapper(FakeSuiteEnv(), ListTraceGenerator())
    assert isinstance(wrapped, TraceHook)
    spec = entry_points.load_entry_point(entry_points.STRESS_PARSER)("trace_mask:rate=0.3")
    assert isinstance(spec, StressSpec) and isinstance(spec, StressTest)
    assert entry_points.load_entry_point(entry_points.IVLR_POLICY).__name__ == "IVLRPolicy"
    for suite, ref in entry_points.DEFAULT_EXPERTS.items():
        expert = entry_points.make_expert(suite)
        assert type(expert).__name__ == ref.rpartition(":")[2] and hasattr(expert, "bind")
    mine = object()
    assert entry_points.make_expert("libero", mine) is mine


def test_entry_point_errors_name_the_form():
    with pytest.raises(ValueError, match="must look like 'module:attr'"):
        entry_points.load_entry_point("wrappers.trace.TraceWrapper")
    with pytest.raises(ImportError, match="has no attribute 'Nope'"):
        entry_points.load_entry_point("wrappers.trace:Nope")


# ---- no import circles inside the core ------------------------------------------------------
KNOWN_CIRCLES: set[frozenset[str]] = set()
"""Circles still there, each with its way out (none now)."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module → the core modules it imports anywhere in its source (function-level imports
    included, ``if TYPE_CHECKING:`` blocks not); a package's own ``__init__`` is not counted as a
    dependency of its children."""
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}

    def resolve(name: str) -> str | None:
        while name and name not in paths:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for mod, path in paths.items():
        tree = ast.parse(path.read_text(), str(path))
        guarded = [n for n in ast.walk(tree) if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test)]
        skip = {id(n) for node in guarded for child in node.body for n in ast.walk(child)}
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        deps: set[str] = set()
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                deps |= {r for a in node.names if (r := resolve(a.name))}
            elif isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
                full = ".".join(base + [node.module]) if node.module else ".".join(base)
                deps |= {r for a in node.names if (r := resolve(f"{full}.{a.name}") or resolve(full))}
        graph[mod] = {d for d in deps if d != mod and not mod.startswith(d + ".")}
    return graph


def circles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_circles():
    found = set(circles(import_graph()))
    new = [sorted(c) for c in found - KNOWN_CIRCLES]
    assert not new, f"import circles in ivlr_gym: {new}"
    gone = [sorted(c) for c in KNOWN_CIRCLES - found]
    assert not gone, f"{gone} no longer a circle: drop it from KNOWN_CIRCLES"


def test_circle_finder_sees_a_circle():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [frozenset("abc")]


def test_image_conventions_have_one_home():
    from ivlr_gym import images
    from ivlr_gym.data.annotate import pseudotrace
    from ivlr_gym.data.io import lerobot
    from ivlr_gym.envs import libero
    from ivlr_gym.training import config, data

    assert libero.IMAGE_CONVENTIONS is images.IMAGE_CONVENTIONS is config.IMAGE_CONVENTIONS is data.IMAGE_CONVENTIONS
    assert data.image_convention_of is images.image_convention_of
    assert set(pseudotrace.VIEW_TRANSFORMS) == set(images.VIEW_TRANSFORMS)
    graph = import_graph()
    for user in (libero, data, pseudotrace, lerobot):
        assert "ivlr_gym.images" in graph[user.__name__], user.__name__
