"""`nox -s mutants`, after `mutmut run`: the mutation score of each module mutmut mutated
(pyproject.toml, [tool.mutmut]), and the surviving mutants to read (`mutmut show NAME`).

    python tests/mutation_score.py [PATTERN ...]   # only the mutants matching (fnmatch), as
                                                   # `mutmut run PATTERN ...` ran them

Score = (killed + timeout) / every mutant checked, "no tests" included: a mutant that no
selected test reaches is a mutant the suite does not guard; mutants not checked yet (a run
stopped early, or a pattern) are counted apart. Writes mutants/score.json."""

from __future__ import annotations

import fnmatch
import json
import re
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

CAUGHT = ("killed", "timeout", "caught by type check")


def module_of(mutant: str) -> str:
    """evalharness.gate.x_decide__mutmut_3 -> evalharness.gate (methods: xǁClassǁname)."""
    return re.split(r"\.x_|\.xǁ", mutant, maxsplit=1)[0]


def main(patterns: list[str]) -> int:
    listing = subprocess.run(
        ["mutmut", "results", "--all", "true"], capture_output=True, text=True, check=True
    ).stdout
    counts: dict[str, Counter[str]] = defaultdict(Counter)
    survivors: dict[str, list[str]] = defaultdict(list)
    for line in listing.splitlines():
        name, _, status = line.strip().rpartition(": ")
        if not name or (patterns and not any(fnmatch.fnmatch(name, p) for p in patterns)):
            continue
        module = module_of(name)
        counts[module][status] += 1
        if status in ("survived", "no tests", "suspicious"):
            survivors[module].append(f"{name} ({status})")
    if not counts:
        print("no mutants recorded: run `mutmut run` first", file=sys.stderr)
        return 2
    total: Counter[str] = sum(counts.values(), Counter())
    rows = {**dict(sorted(counts.items())), "all": total}
    print(
        f"{'module':34} {'checked':>7} {'caught':>7} {'survived':>8} {'no tests':>8}"
        f" {'score':>6} {'unchecked':>9}"
    )
    report = {}
    for module, c in rows.items():
        n = sum(v for k, v in c.items() if k != "not checked")
        caught = sum(c[s] for s in CAUGHT)
        score = caught / n if n else 0.0
        report[module] = {**c, "checked": n, "score": round(score, 4)}
        print(f"{module:34} {n:7d} {caught:7d} {c['survived']:8d} {c['no tests']:8d}"
              f" {100 * score:5.1f}% {c['not checked']:9d}")  # fmt: skip
    report["survivors"] = {m: names for m, names in sorted(survivors.items())}
    Path("mutants").mkdir(exist_ok=True)
    Path("mutants/score.json").write_text(json.dumps(report, indent=1) + "\n")
    print("survivors: mutants/score.json (read one with `mutmut show NAME`)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
