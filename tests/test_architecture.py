"""The house rules: imports point one way, and the wheel installs one package, `tubempc`."""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from harness.cli import ROOT

# package -> folder, as pyproject's package-dir maps them; the folders are layers, bottom first
FOLDERS = {"tubempc.problem": ROOT / "problem", "tubempc.protocol": ROOT / "protocol", "tubempc.agents": ROOT / "agents",
           "tubempc.plant": ROOT / "plant", "tubempc": ROOT / "tubempc"}
FOLDER_RANK = {"tubempc.problem": 0, "tubempc.protocol": 1, "tubempc.agents": 2, "tubempc.plant": 2, "tubempc": 3}

# the layering of the modules (docs/architecture.md), bottom first
LAYERS = [
    ("problem", ["tubempc.problem"]),
    ("vocabulary", ["tubempc.protocol.messages", "tubempc.protocol.actions", "tubempc.protocol.codec",
                    "tubempc.protocol.keys", "tubempc.protocol.rules", "tubempc.protocol.native", "tubempc.protocol"]),
    ("core", ["tubempc.agents.codegen", "tubempc.agents.tick", "tubempc.agents.ocp", "tubempc.agents.controller", "tubempc.plant.world", "tubempc.plant.rows", "tubempc.plant.recorder"]),
    ("sessions", ["tubempc.agents.session", "tubempc.plant.session"]),
    ("shells", ["tubempc.protocol.net", "tubempc.agents.worker", "tubempc.agents.process", "tubempc.plant.process",
                "tubempc.plant.rerun_log", "tubempc.plant.rerun_child", "tubempc.plant.report", "tubempc.sim",
                "tubempc.launcher", "tubempc.status", "tubempc.api", "tubempc.secure", "tubempc.generate", "tubempc.cli", "tubempc.agents",
                "tubempc.plant", "tubempc"]),
]


def modules() -> dict[str, Path]:
    out = {}
    for pkg, folder in FOLDERS.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([pkg, *parts])] = path
    return out


def folder_of(name: str) -> str:
    """The package whose folder holds module `name`: the longest prefix among FOLDERS."""
    return max((p for p in FOLDERS if name == p or name.startswith(p + ".")), key=len)


def layer_of(name: str) -> int:
    """The layer of a module: the longest listed prefix wins."""
    best, layer = -1, None
    for k, (_, mods) in enumerate(LAYERS):
        for m in mods:
            if (name == m or name.startswith(m + ".")) and len(m) > best:
                best, layer = len(m), k
    assert layer is not None, f"{name} is in no layer: add it to LAYERS (and the README)"
    return layer


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules `name` imports (anywhere in the file, lazy imports included)."""
    out = set()
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def test_every_import_points_down_and_none_runs_in_a_circle():
    mods = modules()
    known = set(mods)
    graph = {m: imports(m, p, known) for m, p in mods.items()}
    upward = [f"{m} ({LAYERS[layer_of(m)][0]}) imports {t} ({LAYERS[layer_of(t)][0]})"
              for m, ts in graph.items() for t in ts
              if layer_of(t) > layer_of(m) and not m.startswith(t + ".")]
    assert not upward, "imports that run upward:\n" + "\n".join(sorted(upward))
    # a package's __init__ importing its own submodules is not a circle
    edges = {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in graph.items()}
    state: dict[str, int] = {}

    def visit(m, path):
        state[m] = 1
        for t in edges[m]:
            if state.get(t) == 1:
                raise AssertionError("import circle: " + " -> ".join(path[path.index(t):] + [t]))
            if t not in state:
                visit(t, path + [t])
        state[m] = 2
    for m in sorted(edges):
        if m not in state:
            visit(m, [m])


def test_every_folder_imports_only_the_folders_below_it():
    """problem/ <- protocol/ <- agents/, plant/ (siblings, never each other) <- tubempc/."""
    mods = modules()
    known = set(mods)
    wrong = []
    for m, p in mods.items():
        for t in imports(m, p, known):
            a, b = folder_of(m), folder_of(t)
            if a != b and FOLDER_RANK[b] >= FOLDER_RANK[a]:
                wrong.append(f"{m} ({FOLDERS[a].name}/) imports {t} ({FOLDERS[b].name}/)")
    assert not wrong, "imports across folders that do not point down:\n" + "\n".join(sorted(wrong))
    assert folder_of("tubempc.plant.world") == "tubempc.plant" and FOLDER_RANK["tubempc.agents"] == FOLDER_RANK["tubempc.plant"]


def test_the_layer_check_can_fail(tmp_path):
    src = tmp_path / "mod.py"
    src.write_text("from tubempc.cli import main\n")
    assert "tubempc.cli" in imports("tubempc.problem.mod", src, {"tubempc.cli", "tubempc.problem.mod"})
    assert layer_of("tubempc.cli") > layer_of("tubempc.problem.scenario")


def sideways(path: Path, local: set[str]) -> list[str]:
    """The modules of `local` (the test modules and conftest) that the file at `path` imports, lazily or not."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            found.append(node.module or "")
    return [n for n in found if n.split(".")[0] in local]


def test_test_modules_share_only_the_harness_and_never_import_each_other(tmp_path):
    """What tests share lives in tests/harness/ (its fixtures in conftest.py); no test module imports another."""
    tests = ROOT / "tests"
    local = {p.stem for p in tests.glob("*.py")}
    wrong = [f"{p.relative_to(ROOT)} imports {n}" for p in sorted([*tests.glob("*.py"), *tests.glob("harness/*.py")])
             for n in sideways(p, local)]
    assert not wrong, "imports between test modules (move what they share to tests/harness/):\n" + "\n".join(wrong)
    (tmp_path / "test_a.py").write_text("def f():\n    from test_b import g\n")  # the check can fail
    assert sideways(tmp_path / "test_a.py", {"test_a", "test_b"}) == ["test_b"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    src = tmp_path_factory.mktemp("src") / "tubempc"  # a copy: building writes build/ next to the sources
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "out", "build", "*.egg-info",
                                                              "__pycache__", ".pytest_cache", ".hypothesis"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                        str(out), str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return next(out.glob("tubempc-*.whl"))


def test_the_wheel_installs_one_top_level_package(wheel):
    tops = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"tubempc"}
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"tubempc/agents/controller.py", "tubempc/plant/world.py", "tubempc/protocol/codec.py",
            "tubempc/problem/scenario.py"} <= names


def test_every_module_imports_from_the_installed_wheel(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site = subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          capture_output=True, text=True, check=True).stdout.strip()
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)  # what pip does with a pure wheel, without network or pip in the venv
    names = sorted(m for m in modules())
    code = ("import importlib, tubempc, sys\n"
            f"names = {names!r}\n"
            "for n in names: importlib.import_module(n)\n"
            "assert tubempc.__file__.startswith(sys.argv[1]), tubempc.__file__\n"
            "print(len(names))")
    # the dependencies come from this interpreter's site-packages (a plain path entry: no editable hook)
    env = {**os.environ, "PYTHONPATH": sysconfig.get_path("purelib")}
    env.pop("PYTHONHOME", None)
    r = subprocess.run([str(venv / "bin" / "python"), "-c", code, site], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert int(r.stdout.strip()) == len(names)
