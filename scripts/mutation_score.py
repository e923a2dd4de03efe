"""The mutation score per module from mutmut's results in mutants/ (scripts/mutation.sh).

Score = killed / (killed + survived + timeout + suspicious); mutants no selected test reaches ("no tests") are
counted apart. Prints a Markdown table, then the surviving mutants' names (``mutmut show NAME`` shows each).
"""

import json
import sys
from collections import Counter
from pathlib import Path

from mutmut.stats import status_by_exit_code


def main(mutants: Path = Path("mutants")) -> None:
    rows, survivors = [], []
    for meta in sorted(mutants.rglob("*.py.meta")):
        exit_codes = json.loads(meta.read_text())["exit_code_by_key"]
        if not exit_codes:
            continue
        counts = Counter(status_by_exit_code[code] for code in exit_codes.values())
        judged = counts["killed"] + counts["survived"] + counts["timeout"] + counts["suspicious"]
        module = str(meta.relative_to(mutants)).removesuffix(".meta")
        score = f"{100 * counts['killed'] / judged:.1f} %" if judged else "n/a"
        rows.append(f"| {module} | {len(exit_codes)} | {counts['killed']} | {counts['survived']} | "
                    f"{counts['timeout'] + counts['suspicious']} | {counts['no tests']} | {score} |")
        survivors += [name for name, code in exit_codes.items() if status_by_exit_code[code] == "survived"]
    print("| module | mutants | killed | survived | timeout/suspicious | no tests | score |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    print(f"\nsurvivors ({len(survivors)}):")
    print("\n".join(survivors))


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("mutants"))
