"""Shared by the benchmark scripts: replace one marked section of benchmarks/README.md."""

from __future__ import annotations

import os


def replace_section(tag: str, body: str) -> None:
    """Replace the lines between `<!-- {tag}:begin -->` and `<!-- {tag}:end -->` in
    benchmarks/README.md with `body` (written atomically)."""
    from diffmesh.io import write_text_atomic

    path = os.path.join(os.path.dirname(__file__), "README.md")
    with open(path) as fh:
        doc = fh.read()
    begin, end = f"<!-- {tag}:begin -->", f"<!-- {tag}:end -->"
    if begin not in doc or end not in doc:
        raise SystemExit(f"benchmarks/README.md has no {begin} ... {end} markers")
    head, rest = doc.split(begin, 1)
    _, tail = rest.split(end, 1)
    write_text_atomic(path, f"{head}{begin}\n{body}\n{end}{tail}")
