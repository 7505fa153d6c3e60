"""Write each stage README's param table from the stage's typed config (lib/dshgs/params.py).

    python tools/param_tables.py           # rewrite the tables in place
    python tools/param_tables.py --check   # exit 1 when a README's table is out of date

A README holds the table between the lines `<!-- params:begin -->` and `<!-- params:end -->`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- params:begin -->", "<!-- params:end -->"


def configs() -> dict[str, type]:
    """Stage folder -> its typed config class (the stage module's CONFIG)."""
    from dshgs.pipeline.loader import load_stage

    return {d.name: load_stage(d).module.CONFIG for d in sorted((ROOT / "stages").glob("[0-9][0-9]_*"))}


def render(readme: str, table: str) -> str:
    if BEGIN not in readme or END not in readme:
        raise SystemExit(f"the README lacks the {BEGIN} ... {END} markers")
    head, rest = readme.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{table}{END}{tail}"


def main() -> int:
    from dshgs.params import markdown_table

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    stale = []
    for stage, cls in configs().items():
        path = ROOT / "stages" / stage / "README.md"
        old = path.read_text()
        new = render(old, markdown_table(cls))
        if new != old:
            stale.append(stage)
            if not args.check:
                path.write_text(new)
    if args.check and stale:
        print(f"param tables out of date: {', '.join(stale)}; run python tools/param_tables.py", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
