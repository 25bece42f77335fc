"""Shared by the benchmark scripts: replace one marked section of benchmarks/README.md, and
merge new rows into a results file (`--append`)."""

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


def merged(path: str, meta: dict, rows: list, key) -> dict:
    """The results document of `rows` measured under `meta`, merged into the file at
    `path` if it exists: its rows whose `key(row)` no new row has are kept, all rows
    ordered by their `n`, and `meta` joins its list of runs."""
    import json

    if not os.path.exists(path):
        return dict(meta=meta, rows=rows)
    with open(path) as fh:
        old = json.load(fh)
    metas = old["meta"] if isinstance(old["meta"], list) else [old["meta"]]
    new = {key(r) for r in rows}
    kept = [r for r in old["rows"] if key(r) not in new]
    # by size (stable: each run's order within a size stays)
    both = sorted(kept + rows, key=lambda r: r.get("n", 0))
    return dict(meta=[*metas, meta], rows=both)


def run_meta(**extra) -> dict:
    """What a run is measured on (date, processor, CPU count, the short commit, the
    `XLA_FLAGS` in force), with `extra` (the script's own arguments)."""
    import platform
    import subprocess
    import time

    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"],
        cwd=os.path.dirname(os.path.abspath(__file__)),
        capture_output=True,
        text=True,
    ).stdout.strip()
    return dict(
        date=time.strftime("%Y-%m-%d"),
        machine=platform.processor() or platform.machine(),
        cpus=os.cpu_count(),
        commit=commit,
        # `import diffmesh` adds a compiler flag (diffmesh/_compiler.py) unless opted out;
        # child processes inherit both variables
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        diffmesh_xla_defaults=os.environ.get("DIFFMESH_XLA_DEFAULTS", "on"),
        **extra,
    )


def measured_on(meta: dict) -> str:
    """The start of a table's caption: when, on what, at which commit."""
    return (
        f"Measured {meta['date']} on {meta['machine']} ({meta['cpus']} CPUs), commit "
        f"`{meta['commit']}`"
    )


def extra_flags(meta: dict) -> str:
    """The `--extra LABEL=...` arguments of a run, as its caption shows them (labels only:
    the paths were a machine's own folders)."""
    return "".join(f' --extra "{e.split("=", 1)[0]}=..."' for e in meta.get("extra") or ())


def env_variants(items) -> dict[str, dict[str, str]]:
    """`--env "LABEL=VAR=VALUE"` arguments as `{label: {VAR: VALUE}}` (this code, run with
    one more environment variable); exits naming a malformed one."""
    out = {}
    for item in items:
        parts = item.split("=", 2)
        if len(parts) != 3 or not parts[0] or not parts[1]:
            raise SystemExit(f"--env {item!r}: expected LABEL=VAR=VALUE")
        out[parts[0]] = {parts[1]: parts[2]}
    return out


def env_flags(meta: dict) -> str:
    """The `--env` arguments of a run, as its caption shows them."""
    return "".join(f' --env "{e}"' for e in meta.get("env") or ())


def first_on_path(env: dict, path: str) -> dict:
    """`env` with `path` first on `PYTHONPATH`."""
    return dict(env, PYTHONPATH=os.pathsep.join(filter(None, [path, env.get("PYTHONPATH")])))


def save(path, doc: dict, tag: str, table, readme: bool) -> None:
    """Write the results `doc` to `path` (atomically), print its table, and with
    `readme` put the table into benchmarks/README.md's section `tag`."""
    import json

    from diffmesh.io import write_text_atomic

    write_text_atomic(path, json.dumps(doc, indent=1) + "\n")
    print(table(doc))
    if readme:
        replace_section(tag, table(doc))
