"""docs/api.md's example runs as written (output folder replaced by a temporary one) and
`jaxseq.write_run` writes what `jaxseq run` writes, validated."""

import json
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow  # test A's shapes (63-point contours, 5 boxes): kernels no other quick test compiles
def test_api_example_runs_and_writes_the_run_folder(tmp_path, monkeypatch):
    text = (ROOT / "docs" / "api.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    assert '"runs/api_example"' in code and "jaxseq.write_run(" in code
    out = tmp_path / "api_example"
    monkeypatch.chdir(ROOT)  # the example's config path is relative to the repository root
    ns = {}
    exec(compile(code.replace('"runs/api_example"', repr(str(out))), "docs/api.md", "exec"), ns)
    res = ns["result"]
    assert res.rba_iterations == res.iterations == 3 and res.final["time"] <= res.initial["time"]
    assert ns["result"].final_eps.q.shape == (len(res.task_names), 6)
    assert sorted(p.name for p in ns["paths"]) == ["convergence.png", "history.csv", "summary.json", "tour.png"]
    assert all(p.parent == out and p.is_file() for p in ns["paths"])
    s = json.loads((out / "summary.json").read_text())
    assert s["sequence"] == res.task_names and s["iterations"] == s["rba_iterations"] == 3
    assert s["phases_s"] == dict(res.phases)
    # the result's phases, one clock: the ones optimize ran, each once, none negative
    assert [n for n, _ in res.phases] == ["initial solution", "compile", "rubber band"]
    assert all(t >= 0 for _, t in res.phases)


@pytest.mark.slow  # test A's shapes, as the example above
def test_readme_python_example_runs(tmp_path, monkeypatch):
    """The README's "Python in five lines" runs as written (output folder replaced by a temporary
    one): test A with its config's 30 iterations, the same compiled shapes as the example above."""
    text = (ROOT / "README.md").read_text()
    code = re.search(r"## Python in five lines\n\n```python\n(.*?)```", text, re.S).group(1)
    assert '"runs/mine"' in code
    out = tmp_path / "mine"
    monkeypatch.chdir(ROOT)
    ns = {}
    exec(compile(code.replace('"runs/mine"', repr(str(out))), "README.md", "exec"), ns)
    res = ns["result"]
    assert res.iterations == 30 and res.final["time"] < res.initial["time"]
    assert json.loads((out / "summary.json").read_text())["final"] == res.final


# The application side (files, folders, reports, export, render, the CLI) is the package
# jaxseq.app; the library (every module of jaxseq/ itself) imports none of it.


def _imports(path: pathlib.Path) -> set:
    """The modules ``path`` imports from, absolute (``jaxseq.app._sweep``, ``jaxseq._ik``)."""
    import ast

    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])  # jaxseq or jaxseq.app
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
            mod = node.module if node.level == 0 else ".".join(filter(None, [base, node.module]))
            out |= {f"{mod}.{a.name}" for a in node.names} if node.module is None or node.level == 0 and mod == "jaxseq" else {mod}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
    return {m for m in out if m == "jaxseq" or m.startswith("jaxseq.")}


def test_the_library_imports_no_application_module():
    for path in sorted((ROOT / "jaxseq").glob("*.py")):
        if path.name == "__main__.py":  # `python -m jaxseq` is the command itself
            continue
        bad = {m for m in _imports(path) if m.startswith("jaxseq.app")}
        assert not bad, (path.name, bad)


def test_the_cli_takes_library_names_from_the_public_api():
    """``jaxseq/app/cli.py`` reaches the library only through ``jaxseq``'s public names (its own
    application modules it imports directly), and every public name resolves."""
    import jaxseq

    library = {m for m in _imports(ROOT / "jaxseq" / "app" / "cli.py") if not m.startswith("jaxseq.app")} - {"jaxseq"}
    private = {m for m in library if m.split(".")[-1].startswith("_") or m.removeprefix("jaxseq.").count(".")}
    assert not private, private
    assert {m.split(".")[-1] for m in library} <= set(jaxseq.__all__) | {"reference"}, library
    assert sorted(jaxseq.__all__) == sorted(jaxseq._EXPORTS)
    for name in jaxseq.__all__:
        assert getattr(jaxseq, name) is not None, name
