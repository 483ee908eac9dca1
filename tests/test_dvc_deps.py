"""dvc.yaml's deps cannot drift from the code: each stage depends on every project file its module imports.

The imports are read with `ast` (no module is imported, so this needs neither torch nor open3d): for each
stage, `python -m stages.<name>` runs `stages/__init__.py` and `stages/<name>.py`, and from there every
project module reached through `import x.y` / `from x import y` / `from . import y` (at any depth: the
project imports lazily, inside functions), transitively. Importing `a.b.c` runs `a/__init__.py` and
`a/b/__init__.py` too, so those count. A dep covers a file when it is that file or a folder above it.
"""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path, PurePosixPath

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("safeset", "pipeline", "stages")  # the project's own top-level packages
TEMPLATE = re.compile(r"\$\{([^}]+)\}")


def _dvc() -> dict:
    return yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]


def _params() -> dict:
    return yaml.safe_load((ROOT / "params.yaml").read_text())


def _lookup(params: dict, key: str):
    value = params
    for part in key.split("."):
        value = value[part]
    return value


def resolve_template(entry: str, params: dict) -> str:
    """A dvc.yaml entry with its `${a.b}` references replaced by the params.yaml values (as DVC does)."""
    return TEMPLATE.sub(lambda m: str(_lookup(params, m.group(1).strip())), entry)


def module_path(name: str, root: Path = ROOT) -> Path | None:
    """The file that module ``name`` runs (``.py`` or package ``__init__.py``), ``root`` for a namespace
    package (a folder without ``__init__.py``), None when it is not a project module."""
    parts = name.split(".")
    if parts[0] not in PACKAGES:
        return None
    base = root.joinpath(*parts)
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    if base.is_dir():
        return root  # namespace package: runs no file of its own
    return None


def _module_name(path: Path, root: Path) -> tuple[str, bool]:
    """(dotted name, is a package) of a project file."""
    rel = path.relative_to(root).with_suffix("")
    if rel.name == "__init__":
        return ".".join(rel.parent.parts), True
    return ".".join(rel.parts), False


def _imported_names(path: Path, root: Path) -> set[str]:
    """Every dotted name an import statement in ``path`` may load (also those inside functions); for
    ``from m import x`` both ``m`` and ``m.x`` (``x`` is a submodule or an attribute: only modules resolve)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    name, is_pkg = _module_name(path, root)
    package = name if is_pkg else name.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from ..x import y
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute | ast.Name)
              and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value)  # importlib.import_module("pipeline.x")
    return names


def _files_of(name: str, root: Path) -> tuple[set[Path], bool]:
    """The files importing ``name`` runs (its parent packages' ``__init__.py`` included) and whether ``name``
    itself is a module (False: an attribute imported with ``from m import attr``, or a typo)."""
    parts = name.split(".")
    files: set[Path] = set()
    for i in range(1, len(parts) + 1):
        found = module_path(".".join(parts[:i]), root)
        if found is None:
            return files, False
        if found != root:
            files.add(found)
    return files, True


@cache
def reached_files(module: str, root: Path = ROOT) -> frozenset[Path]:
    """Every project file that running ``python -m module`` executes through imports, transitively."""
    seen: set[Path] = set()
    todo, ok = _files_of(module, root)
    assert ok, f"{module} is not a project module"
    todo = set(todo)
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        for name in _imported_names(path, root):
            files, _ = _files_of(name, root)
            todo |= files - seen
    return frozenset(seen)


def _covered(rel: PurePosixPath, deps: list[PurePosixPath]) -> bool:
    return any(rel == d or d in rel.parents for d in deps)


def _deps(stage: dict, params: dict) -> list[PurePosixPath]:
    return [PurePosixPath(resolve_template(d, params).rstrip("/")) for d in stage.get("deps", [])]


@pytest.mark.parametrize("name", list(_dvc()))
def test_deps_cover_every_imported_project_file(name: str) -> None:
    stage = _dvc()[name]
    module = stage["cmd"].removeprefix("python -m ").split()[0]
    deps = _deps(stage, _params())
    reached = sorted(PurePosixPath(p.relative_to(ROOT).as_posix()) for p in reached_files(module))
    missing = [str(p) for p in reached if not _covered(p, deps)]
    assert not missing, f"dvc.yaml stage {name!r} ({module}) imports files missing from its deps: {missing}"


@pytest.mark.parametrize("name", list(_dvc()))
def test_code_deps_are_imported(name: str) -> None:
    """The other way round: a dep on project code the stage no longer imports reruns it for nothing."""
    stage = _dvc()[name]
    module = stage["cmd"].removeprefix("python -m ").split()[0]
    reached = [PurePosixPath(p.relative_to(ROOT).as_posix()) for p in reached_files(module)]
    stale = [str(d) for d in _deps(stage, _params())
             if d.parts[0] in PACKAGES and not any(_covered(r, [d]) for r in reached)]
    assert not stale, f"dvc.yaml stage {name!r} depends on project code {module} does not import: {stale}"


def test_every_dep_exists_or_is_an_upstream_output() -> None:
    dvc, params = _dvc(), _params()
    empty = [f"{name}: {d!r}" for name, stage in dvc.items() for d in stage.get("deps", [])
             if not resolve_template(d, params).strip()]
    assert not empty, f"dvc.yaml deps that resolve to an empty path (DVC cannot load them): {empty}"
    outs = {PurePosixPath(next(iter(o)) if isinstance(o, dict) else o)
            for s in dvc.values() for key in ("outs", "metrics", "plots") for o in s.get(key, [])}
    bad = [f"{name}: {d}" for name, stage in dvc.items() for d in _deps(stage, params)
           if not (ROOT / d).exists() and not _covered(d, sorted(outs))]
    assert not bad, f"dvc.yaml deps that neither exist nor are a stage's output: {bad}"


# -- outside inputs -------------------------------------------------------------------------------------------

OUTSIDE_INPUTS = {  # stage: the param naming its outside input
    "demos": "demos.path",
    "policy": "policy.checkpoint",
    "sfm": "sfm.mask.path",
    "splat": "splat.mask.path",
}


@pytest.mark.parametrize("name", list(OUTSIDE_INPUTS))
def test_outside_inputs_are_templated_deps(name: str) -> None:
    """DVC hashes the file or folder the param names: a changed file at the same path reruns the stage."""
    key = OUTSIDE_INPUTS[name]
    assert f"${{{key}}}" in _dvc()[name]["deps"], f"dvc.yaml stage {name!r} does not depend on ${{{key}}}"


@pytest.mark.parametrize("name", list(OUTSIDE_INPUTS))
def test_default_outside_input_is_the_tracked_placeholder(name: str) -> None:
    """DVC cannot depend on an empty path: the embedded default names `inputs/none`, tracked in git, which
    the stages read as no outside input."""
    import subprocess

    from stages.common import NO_INPUT, outside_input

    value = _lookup(_params(), OUTSIDE_INPUTS[name])
    assert Path(value) == NO_INPUT and (ROOT / NO_INPUT).is_file()
    assert outside_input(value) is None and outside_input("") is None
    assert outside_input("data/demos.hdf5") == Path("data/demos.hdf5")
    tracked = subprocess.run(["git", "ls-files", "--error-unmatch", str(NO_INPUT)], cwd=ROOT, capture_output=True)
    assert tracked.returncode == 0, f"{NO_INPUT} is not tracked in git"


def test_placeholder_lives_in_pipeline_and_stages_re_export_it() -> None:
    """One constant for pipeline/ (the mask config) and stages/, and pipeline/ never imports stages/."""
    import pipeline.io
    import stages.common

    assert stages.common.NO_INPUT is pipeline.io.NO_INPUT
    assert stages.common.outside_input is pipeline.io.outside_input
    imported = {n for f in (ROOT / "pipeline").rglob("*.py") for n in _imported_names(f, ROOT)}
    assert not [n for n in imported if n.split(".")[0] == "stages"], "pipeline/ imports stages/"


def test_resolve_template_reads_params() -> None:
    params = {"demos": {"path": "/data/x.hdf5"}, "n": 3}
    assert resolve_template("${demos.path}", params) == "/data/x.hdf5"
    assert resolve_template("a/${ n }/b", params) == "a/3/b"
    assert resolve_template("stages/demos.py", params) == "stages/demos.py"


# -- the resolver itself --------------------------------------------------------------------------------------


def test_resolver_follows_lazy_imports_and_parent_packages() -> None:
    files = {p.relative_to(ROOT).as_posix() for p in reached_files("stages.evaluate")}
    # lazy (inside a function) imports of stages/evaluate.py and of what it reaches
    assert {"stages/score.py", "pipeline/demo_store.py", "pipeline/sources/synthetic.py"} <= files
    # `from pipeline.splat import X` runs the package's __init__, which imports its submodules
    assert {"pipeline/splat/__init__.py", "pipeline/splat/model.py", "pipeline/__init__.py"} <= files
    # `from safeset.conventions import f` runs safeset/__init__.py (and what it imports) first
    assert {"safeset/__init__.py", "safeset/runtime.py", "stages/__init__.py"} <= files
    assert not any(f.startswith("tests/") for f in files)


def test_resolver_handles_packages_submodules_and_relative_imports(tmp_path) -> None:
    pkg = tmp_path / "pipeline"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "ns").mkdir()  # a namespace package: no __init__.py
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .a import f\n")
    (pkg / "sub" / "a.py").write_text("def f():\n    from . import b\n    from ..ns import c\n")
    (pkg / "sub" / "b.py").write_text("import numpy\n")
    (pkg / "ns" / "c.py").write_text("from pipeline.sub.a import f as g\n")
    (pkg / "lone.py").write_text("import pipeline.ns.c\nfrom pipeline import sub\n")
    files = {p.relative_to(tmp_path).as_posix() for p in reached_files("pipeline.lone", tmp_path)}
    assert files == {"pipeline/__init__.py", "pipeline/lone.py", "pipeline/ns/c.py", "pipeline/sub/__init__.py",
                     "pipeline/sub/a.py", "pipeline/sub/b.py"}


def test_covered_by_file_or_folder() -> None:
    deps = [PurePosixPath("pipeline/splat"), PurePosixPath("stages/common.py")]
    assert _covered(PurePosixPath("pipeline/splat/model.py"), deps)
    assert _covered(PurePosixPath("stages/common.py"), deps)
    assert not _covered(PurePosixPath("pipeline/splatx.py"), deps)
    assert not _covered(PurePosixPath("stages/common.pyc"), deps)
