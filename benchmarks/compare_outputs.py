"""Compare every number in the JSON files of two ``seeded_outputs.sh`` folders.

    python benchmarks/compare_outputs.py BEFORE AFTER [--rtol R]

Prints EQUAL or DIFF per file (with the first differences) and exits 1 if anything differs.
Timing, device and version fields are skipped; the objective terms renamed on purpose are
matched by :data:`RENAMED_TERMS` under ``terms`` and ``weights`` tables (their old names are
also metric names, which did not change).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

#: Keys whose values differ from run to run (or name the machine): not compared.
SKIP = {"seconds", "timing", "total_s", "jacobian_s", "forward_s", "device", "versions",
        "config_file", "source", "fd_seconds"}
#: The objective's terms renamed on purpose (old -> new), in ``terms`` / ``weights`` tables.
RENAMED_TERMS = {"transient_time": "out_of_band_time",
                 "secondary_collisions": "hull_and_bystander_impulse"}
#: Differences shown per file.
SHOWN = 15


def _renames(path: str, after: dict) -> dict:
    """The renames that apply to the table at ``path``: in a terms or weights table, an old
    name that ``after`` no longer has but whose new name it has."""
    if not path.endswith((".terms", ".weights")):
        return {}
    return {old: new for old, new in RENAMED_TERMS.items() if old not in after and new in after}


def differences(a, b, path: str, rtol: float) -> list[str]:
    """Every place where the JSON values ``a`` (before) and ``b`` (after) differ."""
    out: list[str] = []
    if isinstance(a, dict):
        if not isinstance(b, dict):
            return [f"{path}: a table before, {type(b).__name__} after"]
        names = _renames(path, b)
        for k, v in a.items():
            if k in SKIP:
                continue
            k2 = names.get(k, k)
            if k2 not in b:
                out.append(f"{path}.{k}: missing after")
            else:
                out += differences(v, b[k2], f"{path}.{k}", rtol)
        out += [f"{path}.{k}: new after"
                for k in sorted(set(b) - {names.get(k, k) for k in a} - SKIP)]
    elif isinstance(a, list):
        if not isinstance(b, list) or len(a) != len(b):
            return [f"{path}: a list of {len(a)} before, {b if not isinstance(b, list) else len(b)} after"]
        for i, (x, y) in enumerate(zip(a, b)):
            out += differences(x, y, f"{path}[{i}]", rtol)
    elif isinstance(a, float) or isinstance(b, float):
        try:
            x, y = float(a), float(b)
        except (TypeError, ValueError):
            return [f"{path}: {a!r} vs {b!r}"]
        same = x == y or (math.isnan(x) and math.isnan(y))
        if not same and abs(x - y) > rtol * max(abs(x), abs(y)):
            out.append(f"{path}: {x!r} vs {y!r}")
    elif a != b:
        out.append(f"{path}: {a!r} vs {b!r}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--rtol", type=float, default=0.0,
                    help="relative tolerance (default 0: bit for bit)")
    args = ap.parse_args(argv)
    total = 0
    for f in sorted(args.before.rglob("*.json")):
        name = f.relative_to(args.before).as_posix()
        g = args.after / name
        if not g.exists():
            print(f"MISSING {name}")
            total += 1
            continue
        diff = differences(json.loads(f.read_text()), json.loads(g.read_text()), name,
                           args.rtol)
        print(f"{'DIFF ' if diff else 'EQUAL'} {name}" + (f"  ({len(diff)})" if diff else ""))
        for line in diff[:SHOWN]:
            print("   ", line)
        total += len(diff)
    print("all equal" if not total else f"{total} differences")
    return 1 if total else 0


if __name__ == "__main__":
    sys.exit(main())
