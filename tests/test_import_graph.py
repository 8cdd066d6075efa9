"""The project's import graph, read from the source with ast (nothing is imported): no cycles,
the product apart from the command line and the lab, and the service's import closure free of
pybullet.

An edge is every `import` statement of a module, at module level or inside a function (a lazy
import still ties the two modules together). The service's closure is read twice: what `import
runtime.commands.serve` loads (module-level imports), and everything the service's code can
reach (function-level imports too), but for the functions that build the simulated rig, which
run only with [driver] kind = "sim" (SIMULATION_ONLY)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_iface", "control", "perception", "runtime", "sim_backend")
# The command line: parses arguments, prints, and assembles what a command needs.
COMMAND_LINE = ("runtime.cli", "runtime.commands")
# The lab: benches, evaluation harnesses, figures; used by the command line only.
LAB = ("runtime.lab", "perception.lab")
SERVICE = "runtime.commands.serve"
# Functions that run only on the simulated robot ([driver] kind = "sim", the simulator's
# Fill-Terrain library): their imports are the service's one way to the simulator.
SIMULATION_ONLY = ("runtime.app.build_sim_rig", "runtime.app.build_emulator",
                   "runtime.assembly.generated_library")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            out[_module_name(path)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The deepest project module `name` names (a.b.c, else a.b, else a), or None."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in MODULES:
            return cand
        parts.pop()
    return None


def _nodes_outside(tree: ast.Module, module: str, skip: tuple[str, ...]) -> list[ast.AST]:
    """Every node of the module but those inside the functions (module.qualname) in `skip`."""
    out: list[ast.AST] = []

    def visit(node: ast.AST, qual: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{qual}.{child.name}"
                if name in skip:
                    continue
                out.append(child)
                visit(child, name)
            else:
                out.append(child)
                visit(child, qual)

    visit(tree, module)
    return out


def _imports(module: str, module_level_only: bool,
             skip: tuple[str, ...] = ()) -> dict[str, set[str]]:
    """Project modules `module` imports (under "project"), and the external top-level names
    (under "external"); `skip`: functions (module.qualname) whose imports are left out."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    nodes = _nodes_outside(tree, module, skip)
    if module_level_only:       # module level includes imports under if/try at module level
        nodes = [n for top in tree.body
                 for n in (ast.walk(top) if not isinstance(top, (ast.FunctionDef,
                                                                  ast.AsyncFunctionDef,
                                                                  ast.ClassDef)) else ())]
    project: set[str] = set()
    external: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            # `from pkg import mod` names the module pkg.mod; `from mod import name` names mod
            names = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in MODULES else prefix
                     for a in node.names]
        else:
            continue
        for n in names:
            target = _resolve(n)
            if target is not None:
                if target != module:
                    project.add(target)
            elif n.split(".")[0] not in PACKAGES:
                external.add(n.split(".")[0])
    return {"project": project, "external": external}


def _graph(module_level_only: bool = False) -> dict[str, set[str]]:
    return {m: _imports(m, module_level_only)["project"] for m in MODULES}


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_the_graph_is_read():
    g = _graph()
    assert len(MODULES) > 80
    assert "runtime.config" in g["runtime.commands.serve"]
    assert "firmware_iface.messages" in g["control.kinematics"]


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    cycles = _cycles(_graph())
    assert cycles == [], "import cycles among project modules: " + "; ".join(
        " <-> ".join(c) for c in cycles)


def test_product_never_imports_the_command_line_or_the_lab():
    bad = []
    for m, deps in _graph().items():
        if _within(m, COMMAND_LINE) or _within(m, LAB):
            continue
        bad += [f"{m} imports {d}" for d in sorted(deps)
                if _within(d, COMMAND_LINE) or _within(d, LAB)]
    assert bad == []


def test_the_lab_is_imported_by_the_command_line_only():
    bad = [f"{m} imports {d}" for m, deps in _graph().items() if not _within(m, COMMAND_LINE + LAB)
           for d in deps if _within(d, LAB)]
    assert bad == []


def _closure(start: str, module_level_only: bool = True) -> set[str]:
    """The modules importing `start` loads (module_level_only), or that its code can reach
    (every import but those inside SIMULATION_ONLY)."""
    seen, todo = {start}, [start]
    while todo:
        m = todo.pop()
        for d in _imports(m, module_level_only, SIMULATION_ONLY)["project"]:
            # a module's package __init__ runs first when it is imported
            parts = d.split(".")
            for i in range(1, len(parts) + 1):
                p = ".".join(parts[:i])
                if p in MODULES and p not in seen:
                    seen.add(p)
                    todo.append(p)
    return seen


def test_the_service_closure_holds_no_pybullet():
    closure = _closure(SERVICE)
    assert "runtime.config" in closure and "runtime.loop" in closure
    pulling = sorted(m for m in closure if "pybullet" in _imports(m, True)["external"])
    assert pulling == [], f"{SERVICE} loads pybullet through {pulling}"
    sim = sorted(m for m in closure if m.startswith("sim_backend")
                 and "pybullet" in _imports(m, False)["external"])
    assert sim == [], f"{SERVICE} loads the simulator modules {sim}"


def test_what_the_rockstep_command_loads_before_a_command_runs_holds_no_pybullet():
    """`rockstep serve` is the service's process: the CLI imports every command module to
    register it, and `bench` every bench module, all before the service starts."""
    starts = [m for m in MODULES if m == "runtime.cli" or _within(m, ("runtime.commands",))
              or _within(m, ("runtime.lab.benches",))]
    loaded = set().union(*(_closure(m) for m in starts))
    pulling = sorted(m for m in loaded if "pybullet" in _imports(m, True)["external"]
                     or m.startswith("sim_backend"))
    assert pulling == [], f"`rockstep` loads pybullet or the simulator through {pulling}"


def test_everything_the_services_code_can_reach_holds_no_pybullet_lab_or_command_line():
    """Function-level imports too: a lazy import in a module the service runs is loaded the
    first time that code runs. Only the simulated rig's builders may reach the simulator."""
    closure = _closure(SERVICE, module_level_only=False)
    assert "runtime.assembly" in closure and "runtime.onboard" in closure
    assert "perception.worker" in closure and "control.crawl" in closure
    pulling = sorted(m for m in closure
                     if "pybullet" in _imports(m, False, SIMULATION_ONLY)["external"])
    assert pulling == [], f"{SERVICE} can load pybullet through {pulling}"
    sim = sorted(m for m in closure if _within(m, ("sim_backend",)))
    assert sim == [], f"{SERVICE} can load the simulator modules {sim}"
    lab = sorted(m for m in closure if _within(m, LAB))
    assert lab == [], f"{SERVICE} can load the lab modules {lab}"
    cli = sorted(m for m in closure if _within(m, COMMAND_LINE) and m not in (SERVICE, "runtime.commands"))
    assert cli == [], f"{SERVICE} can load other commands {cli}"


def test_the_simulation_only_functions_exist_and_reach_the_simulator():
    """SIMULATION_ONLY names real functions, each importing the simulator (else it is stale)."""
    for qual in SIMULATION_ONLY:
        module, _, name = qual.rpartition(".")
        tree = ast.parse(MODULES[module].read_text())
        fn = next((n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == name), None)
        assert fn is not None, f"{qual}: no such function"
        names = {a.name if isinstance(n, ast.Import) else n.module or ""
                 for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))
                 for a in n.names}
        assert any(x.startswith("sim_backend") for x in names), f"{qual} imports no simulator"
