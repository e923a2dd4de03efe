"""The package's layers: light faces, no shadowed submodule, reading results without the trainer's stack."""

import subprocess
import sys


def run(code):
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_robustgrad_ppo_train_is_the_module_and_the_config_needs_no_torch():
    out = run("import sys\nimport robustgrad.ppo as ppo\nprint('torch' in sys.modules)\n"
              "import robustgrad.ppo.train as T\nprint(type(T).__name__, callable(T.update), callable(T.train))\n"
              "import robustgrad.ppo.evaluate as E\nprint(type(E).__name__)")
    assert out.stdout.split("\n")[:3] == ["False", "module True True", "module"], out.stderr


def test_help_imports_no_torch():
    out = run("import sys\nfrom robustgrad.ppo.cli import train_main\n"
              "try:\n    train_main(['--help'])\nexcept SystemExit:\n    pass\n"
              "print('torch' in sys.modules, 'gymnasium' in sys.modules)")
    assert out.stdout.strip().splitlines()[-1] == "False False", out.stderr


def test_reading_records_and_building_tables_imports_none_of_the_trainers_stack():
    out = run("import sys\nfrom robustgrad.experiments import figures, records, stats, tables\n"
              "run = records.load_records(['docs/results/main/Hopper-v5__ppo__s1.json.gz'])[0]\n"
              "print(round(run.final_return(), 1), stats.iqm([[0.1, 0.4], [0.3, 0.2]], reps=20).value)\n"
              "print([m for m in ('torch', 'gymnasium', 'tensorboard', 'numba', 'mujoco') if m in sys.modules])")
    lines = out.stdout.strip().splitlines()
    assert lines[-1] == "[]", out.stderr
    assert float(lines[0].split()[0]) > 0


def library_modules():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    return {".".join(p.relative_to(root).with_suffix("").parts).removesuffix(".__init__"): p
            for top in ("robustgrad", "integrations") for p in (root / top).rglob("*.py")}


def test_no_import_cycle_between_library_modules():
    import ast

    modules = library_modules()
    graph = {}
    for name, path in modules.items():
        edges = set()
        tree = ast.parse(path.read_text())
        typing_only = {id(inner) for node in ast.walk(tree) if isinstance(node, ast.If)
                       and ast.unparse(node.test) == "TYPE_CHECKING" for inner in ast.walk(node)}
        for node in ast.walk(tree):
            if id(node) in typing_only:  # `if TYPE_CHECKING:` imports never run
                continue
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            edges |= {t for t in targets if t in modules and t != name}
        graph[name] = edges

    def reaches(start, goal, seen):
        return any(n == goal or (n not in seen and not seen.add(n) and reaches(n, goal, seen)) for n in graph[start])

    packages = {name for name in modules if modules[name].name == "__init__.py"}
    cycles = [(a, b) for a in graph for b in graph[a]
              if b not in packages and a not in packages and reaches(b, a, set())]
    assert not cycles


def test_no_library_module_over_600_lines():
    long = {name: n for name, p in library_modules().items() if (n := len(p.read_text().splitlines())) > 600}
    assert not long


def test_the_readme_is_a_landing_page():
    from pathlib import Path

    lines = (Path(__file__).resolve().parents[1] / "README.md").read_text().splitlines()
    assert len(lines) <= 250 and max(len(line) for line in lines) <= 400


def test_the_package_faces_name_their_public_api_statically_and_load_it_lazily():
    """`__all__`, the lazy loader's table and the `if TYPE_CHECKING:` imports (what IDEs and type checkers read)
    name the same objects, each resolves to the object of its module, and importing the faces imports no torch."""
    import ast
    import importlib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for face in ("robustgrad", "robustgrad.gmom"):
        module = importlib.import_module(face)
        tree = ast.parse((root / face.replace(".", "/") / "__init__.py").read_text())
        checked = next(node for node in tree.body if isinstance(node, ast.If) and ast.unparse(node.test) == "TYPE_CHECKING")
        static = {alias.name: node.module for node in checked.body for alias in node.names}
        assert sorted(module.__all__) == sorted(module._EXPORTS) == sorted(static), face
        for name in module.__all__:
            assert getattr(module, name) is getattr(importlib.import_module(static[name]), name), (face, name)
    out = run("import sys, robustgrad, robustgrad.gmom\nprint('torch' in sys.modules)")
    assert out.stdout.strip() == "False", out.stderr
