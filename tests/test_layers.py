"""The package's layers, held by the import-linter contracts in pyproject.toml:
a backward import (a stage importing the pipeline, calibrate importing
measure, the simulator importing what it judges) or an import cycle fails CI."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _lint_imports(*args):
    exe = shutil.which("lint-imports")
    if exe is None:
        pytest.fail("lint-imports not found: install the test extra (import-linter)")
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([exe, "--no-cache", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)


def test_every_import_contract_is_kept():
    r = _lint_imports()
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


def test_a_backward_import_breaks_a_contract(tmp_path):
    """The contracts can fail: a copy of the package where measure imports
    calibrate is reported broken."""
    src = tmp_path / "src"
    shutil.copytree(ROOT / "src" / "microcal", src / "microcal",
                    ignore=shutil.ignore_patterns("__pycache__", "data"))
    bad = src / "microcal" / "measure" / "_backward.py"
    bad.write_text("from microcal.calibrate import methods  # noqa: F401\n")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    env = dict(os.environ, PYTHONPATH=str(src))
    r = subprocess.run([shutil.which("lint-imports") or "lint-imports", "--no-cache"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "calibrate and measure are independent of each other BROKEN" in r.stdout



#: copies still to move onto microcal.camera.distortion.brown_polynomial
#: (the telecentric plate model's distortion); empty this when they go
_KERNEL_COPIES_TO_MOVE: set[str] = set()


def test_the_distortion_polynomial_is_written_once():
    """The Brown polynomial (its radial factor in Horner form or its
    tangential terms) appears only in camera/distortion.py: projection,
    undistortion, the simulator and the report call that kernel."""
    import re

    pattern = re.compile(r"r2 \* \(k|\* \(r2 \+ 2(\.0)? \* [xy]|2(\.0)? \* p1 \* x \* y")
    hits = []
    for path in sorted((ROOT / "src" / "microcal").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel == "src/microcal/camera/distortion.py" or rel in _KERNEL_COPIES_TO_MOVE:
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if pattern.search(line):
                hits.append(f"{rel}:{n}: {line.strip()}")
    assert not hits, "copies of the distortion polynomial:\n" + "\n".join(hits)


#: functions over the limit that are still to be split, by "module:function"
#: (empty this as they are split; a new long function fails the test)
_LONG_FUNCTIONS_TO_SPLIT: set[str] = set()
MAX_FUNCTION_LINES = 100


def _code_lines(fn, lines) -> int:
    """Lines of code of a function body: no blank, comment-only or docstring lines."""
    import ast

    body = fn.body
    doc = set()
    if isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
            and isinstance(body[0].value.value, str):
        doc = set(range(body[0].lineno, body[0].end_lineno + 1))
    n = 0
    for i in range(body[0].lineno, fn.end_lineno + 1):
        text = lines[i - 1].strip()
        if i not in doc and text and not text.startswith("#"):
            n += 1
    return n


def test_no_function_is_longer_than_100_lines_of_code():
    import ast

    pkg = ROOT / "src" / "microcal"
    long = {}
    for path in sorted(pkg.rglob("*.py")):
        src = path.read_text()
        lines = src.splitlines()
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = _code_lines(node, lines)
                if n > MAX_FUNCTION_LINES:
                    long[f"{path.relative_to(pkg).as_posix()}:{node.name}"] = n
    new = {k: v for k, v in long.items() if k not in _LONG_FUNCTIONS_TO_SPLIT}
    assert not new, f"functions over {MAX_FUNCTION_LINES} lines of code: {new}"
    stale = _LONG_FUNCTIONS_TO_SPLIT - set(long)
    assert not stale, f"split already, remove from _LONG_FUNCTIONS_TO_SPLIT: {sorted(stale)}"


def test_the_line_count_counts_code_only():
    import ast

    src = 'def f(x):\n    """Doc\n    string."""\n    # a comment\n\n    y = x\n    return y\n'
    assert _code_lines(ast.parse(src).body[0], src.splitlines()) == 2


def imports_inside_functions(pkg=ROOT / "src" / "microcal") -> dict:
    """``{module: count}`` of import statements inside function bodies."""
    import ast

    out = {}
    for path in sorted(Path(pkg).rglob("*.py")):
        tree = ast.parse(path.read_text())
        n = 0
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                # the imports whose nearest enclosing function is fn
                stack = list(ast.iter_child_nodes(fn))
                while stack:
                    node = stack.pop()
                    if isinstance(node, (ast.Import, ast.ImportFrom)):
                        n += 1
                    elif not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                        stack.extend(ast.iter_child_nodes(node))
        if n:
            out[path.relative_to(pkg).as_posix()] = n
    return out


def test_one_import_style():
    """The package imports its own modules by their full names
    (``from microcal.camera import ...``), never relatively: a module moved
    to another package keeps meaning what it imported."""
    import ast

    rel = []
    for path in sorted((ROOT / "src" / "microcal").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                rel.append(f"{path.relative_to(ROOT).as_posix()}:{node.lineno}")
    assert not rel, "relative imports: " + ", ".join(rel[:10])


def test_the_import_count_counts_imports_in_functions_only(tmp_path):
    (tmp_path / "m.py").write_text("import os\n\ndef f():\n    import re\n    def g():\n"
                                   "        from json import dumps\n    if 1:\n        import ast\n")
    assert imports_inside_functions(tmp_path) == {"m.py": 3}


if __name__ == "__main__":  # python tests/test_layers.py: the figures of the layers' README rows
    counts = imports_inside_functions()
    print(f"imports inside function bodies: {sum(counts.values())}")
