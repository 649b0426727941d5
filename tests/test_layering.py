"""The shape of the code, kept true: `pirnet/` is pure computation (no files, nothing of
`calib`), loading a bench file imports no simulator, live recording uses no simulator code,
no module grows past 600 lines and no command of the CLI past ~30 lines of body."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_MODULE_LINES = 600
MAX_COMMAND_LINES = 35  # "no command body over ~30 lines": the body, docstring excluded


def _modules(*packages: str) -> list[Path]:
    return sorted(p for pkg in packages for p in (ROOT / pkg).rglob("*.py"))


def _imports(tree: ast.AST) -> set[str]:
    out = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.level == 0 and n.module:
            out.add(n.module)
    return out


def _file_io(tree: ast.AST) -> list[str]:
    """Calls that read or write files: open(), torch.save/load, np.save/load/savez, h5py."""
    found = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Call):
            f = n.func
            if isinstance(f, ast.Name) and f.id == "open":
                found.append(f"open() at line {n.lineno}")
            if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and (
                    (f.value.id == "torch" and f.attr in ("save", "load"))
                    or (f.value.id in ("np", "numpy") and f.attr in ("save", "load", "savez", "savez_compressed"))):
                found.append(f"{f.value.id}.{f.attr}() at line {n.lineno}")
    return found


@pytest.mark.parametrize("path", _modules("pirnet"), ids=lambda p: str(p.relative_to(ROOT)))
def test_pirnet_is_pure_computation(path):
    tree = ast.parse(path.read_text())
    imported = _imports(tree)
    assert not {m for m in imported if m == "calib" or m.startswith("calib.")}, "pirnet/ must not import calib"
    assert "h5py" not in imported, "file formats live in calib/ (tables: calib.lut.table_file; checkpoints: calib.learning.checkpoint)"
    assert not _file_io(tree), _file_io(tree)


def test_the_checker_sees_file_io_and_calib_imports():
    """The rule above can fail: it flags what it is meant to flag."""
    tree = ast.parse("import h5py\nfrom calib.data import files\ntorch.save(x, 'p')\nwith open('f') as f: pass\n")
    assert {"h5py", "calib.data"} <= _imports(tree)
    assert len(_file_io(tree)) == 2


def test_loading_a_bench_file_imports_no_simulator():
    code = ("import sys; from calib.config.bench import load_bench; load_bench(); "
            "print(sorted(m for m in sys.modules if m.startswith('calib.sim')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", f"calib.config.bench pulls in the simulator: {r.stdout}"


@pytest.mark.parametrize("path", [ROOT / "calib/track/record.py", ROOT / "calib/track/feeds.py"],
                         ids=lambda p: p.name)
def test_live_recording_uses_no_simulator_code(path):
    imported = _imports(ast.parse(path.read_text()))
    assert not {m for m in imported if m.startswith("calib.sim")}, "a stream's layout lives in calib.config.trajectory"


def test_no_module_is_over_600_lines():
    long = {str(p.relative_to(ROOT)): n for p in _modules("pirnet", "calib")
            if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES}
    assert not long, f"split these modules (over {MAX_MODULE_LINES} lines): {long}"


def _command_bodies():
    for path in _modules("calib/cli"):
        for n in ast.parse(path.read_text()).body:
            if isinstance(n, ast.FunctionDef) and n.body:
                body = n.body[1:] if isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant) else n.body
                if body:
                    yield f"{path.name}:{n.name}", body[-1].end_lineno - body[0].lineno + 1


def test_every_command_of_the_cli_is_thin():
    fat = {name: n for name, n in _command_bodies() if n > MAX_COMMAND_LINES}
    assert not fat, f"move the decisions into the step's package: {fat}"
