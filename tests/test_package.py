"""The package as a user gets it: a clone that runs without install, editable and wheel
installs, the layout rules (no import cycle, module and function sizes, no regular package
named ``kernels``), and an import that touches neither Triton nor a GPU."""
from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

from tests.utils import REPO

SOURCE_DIRS = ("paiworld", "kernels", "benchmarks")
# The clone's own code, run as a user would: editable finders of an install are dropped first,
# so only the path decides where paiworld comes from.
_NO_INSTALL = ("import sys\n"
               "sys.meta_path[:] = [f for f in sys.meta_path\n"
               "                    if not type(f).__module__.startswith('__editable__')]\n")


def _python(code: str, *, cwd: Path, env_extra: dict | None = None, timeout: float = 600):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "TRITON_INTERPRET")}
    env.update(env_extra or {})
    run = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=timeout)
    assert run.returncode == 0, f"exit {run.returncode}\n{run.stdout}\n{run.stderr[-4000:]}"
    return run.stdout


def _where_from(root: Path, kernel_dir: Path) -> str:
    """Code that imports every layer and checks where paiworld and its kernels come from."""
    return _NO_INSTALL + f"""
import importlib.util, pathlib
import paiworld, paiworld.kernels
from paiworld.kernels.geo_rope import op as rope_op
from paiworld.kernels.attention import op as attention_op
from paiworld.kernels.relation_loss import op as loss_op
root, kernel_dir = pathlib.Path({str(root)!r}), pathlib.Path({str(kernel_dir)!r})
assert pathlib.Path(paiworld.__file__).resolve().parent == root / "paiworld", paiworld.__file__
assert [pathlib.Path(p) for p in paiworld.kernels.__path__] == [kernel_dir], \\
    paiworld.kernels.__path__
assert pathlib.Path(rope_op.__file__).resolve().is_relative_to(kernel_dir), rope_op.__file__
spec = importlib.util.find_spec("kernels")
assert spec is None or spec.origin is None, f"a regular package 'kernels': {{spec.origin}}"
print("ok")
"""


def test_clone_runs_without_install():
    """From the clone's root and through ``PYTHONPATH`` from elsewhere."""
    code = _where_from(REPO, REPO / "kernels")
    assert "ok" in _python(code, cwd=REPO)
    assert "ok" in _python(code, cwd=REPO / "docs", env_extra={"PYTHONPATH": str(REPO)})


@pytest.mark.slow
@pytest.mark.parametrize("module", ["paiworld.demo", "benchmarks.run", "paiworld._cpp"])
def test_clone_runs_the_commands_from_its_root(module):
    code = _NO_INSTALL + f"import runpy, sys\nsys.argv = ['{module}', '--help']\n" \
        f"runpy.run_module('{module}', run_name='__main__')\n"
    run = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0 and "usage" in run.stdout, run.stdout + run.stderr[-2000:]


def test_import_touches_no_triton_or_gpu():
    code = _NO_INSTALL + """
import sys
import paiworld
assert paiworld.nn.MultiViewDiT and paiworld.ops.cross_view_attention
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("triton", "matplotlib"))
assert not loaded, loaded
assert "paiworld._cpp" not in sys.modules
import torch
assert not torch.cuda.is_initialized()
print("ok")
"""
    assert "ok" in _python(code, cwd=REPO)


def test_kernels_directory_is_no_regular_package():
    assert not (REPO / "kernels" / "__init__.py").exists()
    assert (REPO / "paiworld" / "kernels.py").is_file()


def _modules():
    for top in SOURCE_DIRS:
        for path in sorted((REPO / top).rglob("*.py")):
            yield path


def test_modules_and_functions_stay_small():
    """No module over 400 lines; no function over 80 (kernels included)."""
    big = []
    for path in _modules():
        text = path.read_text()
        if text.count("\n") > 400:
            big.append(f"{path.relative_to(REPO)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > 80:
                    big.append(f"{path.relative_to(REPO)}:{node.lineno} {node.name} {length}")
    assert not big, "\n".join(big)


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "kernels":
        parts = ["paiworld", "kernels", *parts[1:]]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The package's modules that ``path`` imports anywhere in it (functions included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1]
                                + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base
                       for a in node.names]
        else:
            continue
        out |= {t for t in targets if t in known and t != name}
    return out


def test_no_import_cycle():
    """Imports between the package's modules (module-level and inside functions) form no
    cycle."""
    paths = {_module_name(p): p for p in _modules() if _module_name(p).startswith("paiworld")}
    graph = {name: _imports(path, name, set(paths)) for name, path in paths.items()}
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = stack[stack.index(nxt):] + [nxt]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


_HISTORY = re.compile(r"20\d\d-[01]\d-[0-3]\d|\b[Ii]ssue \d|\bthe bar\b|\bused to\b")
# In the package, kernels and C++ sources also no card names or work sessions (benchmarks
# and tests name the devices they report on, and pytest's or a process's sessions).
_HISTORY_IN_SOURCES = re.compile(r"\bH[12]00\b|\bsessions?\b")


def test_no_history_in_code():
    """Comments and docstrings state constraints, not history: no dates, issue numbers, card
    names or "used to" in the package, kernels, C++ sources, benchmarks' code and tests."""
    hits = []
    tests = [p for p in (REPO / "tests").glob("*.py") if p.name != Path(__file__).name]
    files = [*_modules(), *(REPO / "csrc").glob("*"), *tests]
    for path in files:
        source = path.relative_to(REPO).parts[0] in ("paiworld", "kernels", "csrc")
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if _HISTORY.search(line) or (source and _HISTORY_IN_SOURCES.search(line)):
                hits.append(f"{path.relative_to(REPO)}:{i}: {line.strip()}")
    assert not hits, "\n".join(hits)


_NOT_SOURCES = shutil.ignore_patterns(".git", "__pycache__", "*.egg-info", "build", "dist",
                                      ".pytest_cache", ".benchmarks", "runs", "out", ".*")


def _build(kind: str, out: Path) -> Path:
    """A wheel (``pip wheel``) or a source distribution (setuptools' ``build_sdist``) of a copy
    of the clone, offline: the installed setuptools builds it, no isolation."""
    src = out / "src"
    shutil.copytree(REPO, src, ignore=_NOT_SOURCES)
    if kind == "wheel":
        cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
               "-q", "-w", str(out), str(src)]
    else:
        cmd = [sys.executable, "-c", "import setuptools.build_meta as b, sys; "
               "print(b.build_sdist(sys.argv[1]))", str(out)]
    run = subprocess.run(cmd, cwd=src, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr[-4000:]
    (built,) = out.glob("*.whl" if kind == "wheel" else "*.tar.gz")
    return built


@pytest.mark.slow
def test_wheel_installs_kernels_and_builds_the_cpp_backend(tmp_path):
    """A wheel of the clone: ``paiworld.kernels`` inside ``paiworld/``, no top-level
    ``kernels``; installed (``pip --target``) and run from elsewhere, it imports its own
    kernels and compiles the C++ backend from its installed sources."""
    wheel = _build("wheel", tmp_path)
    names = zipfile.ZipFile(wheel).namelist()
    assert not [n for n in names if n.split("/")[0] in ("kernels", "csrc", "tests")], names
    for member in ("paiworld/kernels.py", "paiworld/kernels/geo_rope/op.py",
                   "paiworld/csrc/geo_rope.cpp", "paiworld/py.typed"):
        assert member in names, member
    site = tmp_path / "site"
    run = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                          str(site), str(wheel)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-4000:]
    code = _where_from(site, site / "paiworld" / "kernels") + """
import torch
from paiworld import _cpp, ops, reference
from paiworld._cpp import build
assert build._source_dir() == pathlib.Path(paiworld.__file__).parent / "csrc"
assert _cpp.unavailable_reason() is None, _cpp.unavailable_reason()
import os
assert str(build.build_dir()).startswith(os.environ["PAIWORLD_CACHE_DIR"]), build.build_dir()
x = torch.randn(1, 6, 2, 8)
geo = (torch.nn.functional.normalize(torch.randn(1, 6, 3), dim=-1), torch.randn(1, 2, 12),
       *paiworld.geo_rope_frequencies(8))
out = ops.geo_rope(x, *geo, num_views=2, backend="cpp")
ref = reference.geo_rope(x, *geo, num_views=2)
assert torch.allclose(out, ref, atol=1e-5), (out - ref).abs().max()
print("ok")
"""
    env = {"PYTHONPATH": str(site), "PAIWORLD_CACHE_DIR": str(tmp_path / "cache")}
    assert "ok" in _python(code, cwd=tmp_path, env_extra=env)


@pytest.mark.slow
def test_editable_install_imports_the_clone(tmp_path):
    """``pip install -e`` into a fresh virtual environment (sharing this one's packages): from
    elsewhere, paiworld and its kernels come from the clone."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip",
                    str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    # This interpreter's pip installs into the venv; the build sees this environment's
    # setuptools through the venv's system site packages.
    run = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                          "--no-deps", "--no-build-isolation", "-q", "-e", str(REPO)],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-4000:]
    code = _where_from(REPO, REPO / "kernels").replace(_NO_INSTALL, "")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "TRITON_INTERPRET")}
    run = subprocess.run([str(python), "-c", code], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0 and "ok" in run.stdout, run.stdout + run.stderr[-4000:]


@pytest.mark.slow
def test_sdist_carries_what_its_tests_need(tmp_path):
    """The source distribution holds the kernels, C++ sources, tests, benchmarks, docs and
    licence, and its own test suite's layout test passes from the unpacked tree."""
    sdist = _build("sdist", tmp_path)
    with tarfile.open(sdist) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
        tar.extractall(tmp_path / "unpacked", filter="data")
    for member in ("LICENSE", "README.md", "docs/conventions.md", "kernels/geo_rope/op.py",
                   "csrc/bindings.cpp", "tests/conftest.py", "tests/utils.py",
                   "benchmarks/harness.py", "paiworld/kernels.py", "requirements-dev.txt"):
        assert member in names, member
    (root,) = (tmp_path / "unpacked").iterdir()
    code = _where_from(root, root / "kernels")
    assert "ok" in _python(code, cwd=root)
