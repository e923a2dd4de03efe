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
