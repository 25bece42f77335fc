"""The README tables of the benchmarks are the saved results, rendered: regenerating a
table from its results file gives exactly the text between its markers in
benchmarks/README.md (a table edited by hand, or results re-measured without the table,
fails here)."""

import importlib.util
import json
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[1] / "benchmarks"


def _module(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize(
    "script,results,tag",
    [("bench_generate", "generate.json", "generate"), ("bench_quality", "quality.json", "quality")],
)
def test_readme_table_is_the_saved_results(script, results, tag):
    doc = json.loads((ROOT / "results" / results).read_text())
    text = (ROOT / "README.md").read_text()
    begin, end = f"<!-- {tag}:begin -->", f"<!-- {tag}:end -->"
    shown = text.split(begin, 1)[1].split(end, 1)[0].strip("\n")
    assert shown == _module(script).table(doc)
    assert len(doc["rows"]) >= 4
