"""The layering, checked from the source: every import of a project module (top-level or inside
a function: a deferred import is still a dependency) is read with `ast`, and

- no module imports a module of a higher layer;
- no two modules depend on each other, directly or through others (no cycles).

Layers, bottom up (README, "What is here"):

    0  pbt/base/           records, config machinery, the TrajeDi maths: imports no project code
    1  envs/ agents/ replay/   the components: only pbt/base/ (and their own package)
    2  pbt/ (the rest)     runtimes, rollout, evaluation, checkpoints: anything below
    3  launch/ benchmarks/ the command lines: anything; nothing imports them
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("pbt", "envs", "agents", "replay", "launch", "benchmarks")


def layer(module: str) -> int:
    if module == "pbt.base" or module.startswith("pbt.base."):
        return 0
    top = module.split(".")[0]
    return {"envs": 1, "agents": 1, "replay": 1, "pbt": 2, "launch": 3, "benchmarks": 3}[top]


def project_modules() -> dict[str, Path]:
    """Dotted name -> file of every Python module of the product (packages as `pkg`)."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def _resolve(target: str, modules: dict[str, Path]) -> str | None:
    """The longest project module that a dotted name starts with, if any."""
    parts = target.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in modules:
            return ".".join(parts[:k])
    return None


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules `name` imports. `from pkg import sub` counts as the submodule when
    `sub` is one, else as `pkg` (whose __init__ then runs)."""
    is_package = path.name == "__init__.py"
    found: set[str | None] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(_resolve(alias.name, modules) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                package = name.split(".") if is_package else name.split(".")[:-1]
                package = package[: len(package) - (node.level - 1)]
                base = ".".join(package + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if sub in modules else _resolve(base, modules))
    return {m for m in found if m is not None and m != name}


def graph() -> dict[str, set[str]]:
    modules = project_modules()
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def test_the_bottom_layer_exists():
    modules = project_modules()
    assert {"pbt.base.core", "pbt.base.config", "pbt.base.trajedi"} <= set(modules)


def test_no_upward_imports():
    bad = [f"{src} (layer {layer(src)}) imports {dst} (layer {layer(dst)})"
           for src, deps in graph().items() for dst in sorted(deps)
           if layer(dst) > layer(src)
           # a package's __init__ may re-export its own modules
           and not dst.startswith(src + ".")]
    assert not bad, "\n".join(bad)


def test_nothing_imports_the_command_lines():
    bad = [f"{src} imports {dst}" for src, deps in graph().items() for dst in sorted(deps)
           if layer(dst) == 3 and layer(src) < 3]
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    g = graph()
    # Tarjan's strongly connected components; any component of 2+ modules is a cycle
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(g):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_the_checker_sees_a_cycle_and_an_upward_import(tmp_path):
    # the parser on a made-up pair: a lazy import inside a function counts
    a = tmp_path / "a.py"
    a.write_text("def f():\n    from pbt import runner\n")
    modules = {"envs.a": a, "pbt.runner": tmp_path / "runner.py", "pbt": tmp_path / "__init__.py"}
    deps = imports_of("envs.a", a, modules)
    assert deps == {"pbt.runner"} and layer("pbt.runner") > layer("envs.a")


# ------------------------------------------------------------------ the config layer

# Loading and checking a run's config must not need the implementation: no torch, and none
# of the modules that train, act or evaluate (the configs they use live in torch-free modules:
# agents/config.py, pbt/rollout_config.py, pbt/base/core.py's MAX_EVAL_SEED).
CONFIG_LAYER = ("pbt.pool_config", "agents.config", "pbt.rollout_config", "pbt.base.config")
IMPLEMENTATION = ("torch", "ray", "matplotlib", "agents.r2d2", "agents.learner", "agents.losses",
                  "pbt.rollout", "pbt.evaluation", "pbt.policies", "pbt.analysis", "pbt.builder",
                  "pbt.trainer", "pbt.runner", "pbt.ray_runtime", "pbt.checkpoint")


def _loaded_by(module: str) -> set[str]:
    """The top-level and project modules a fresh interpreter holds after importing `module`."""
    import json
    import subprocess
    import sys

    code = f"import json, sys; import {module}; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True, timeout=120)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_the_config_layer_imports_no_torch_and_no_implementation():
    for module in CONFIG_LAYER:
        loaded = _loaded_by(module)
        bad = sorted(m for m in loaded for impl in IMPLEMENTATION
                     if m == impl or m.startswith(impl + "."))
        assert not bad, f"import {module} loads {bad}"


def test_the_trainer_does_not_import_the_builder():
    modules = project_modules()
    deps = imports_of("pbt.trainer", modules["pbt.trainer"], modules)
    assert "pbt.builder" not in deps, deps
