"""Compare two result records (`bench.run` JSON, or store cells) episode by episode, every field but the timings.

    python -m bench.diagnostics.compare_records A.json B.json      exit 0 when the episodes are identical, 1 when not
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

TIMING_FIELDS = ("plan_ms", "plan_ms_mean")


def differences(a: dict, b: dict) -> list[str]:
    """Where the episodes of two records differ (empty: identical but for their timings)."""
    ea, eb = a["episodes"], b["episodes"]
    if len(ea) != len(eb):
        return [f"{len(ea)} episodes against {len(eb)}"]
    out = []
    for i, (x, y) in enumerate(zip(ea, eb)):
        fields = sorted(k for k in set(x) | set(y) if k not in TIMING_FIELDS and x.get(k) != y.get(k))
        if fields:
            out.append(f"episode {i} (seed {x.get('seed')}): {', '.join(fields)}")
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m bench.diagnostics.compare_records A.json B.json", file=sys.stderr)
        return 2
    a, b = (json.loads(Path(p).read_text()) for p in argv)
    diff = differences(a, b)
    commits = [r.get("git", {}).get("commit", "?")[:8] for r in (a, b)]
    print(f"{len(a['episodes'])} episodes, commits {commits[0]} -> {commits[1]}: "
          + ("identical but for the timings" if not diff else f"{len(diff)} differ"))
    for line in diff[:10]:
        print("  " + line)
    return 0 if not diff else 1


if __name__ == "__main__":
    sys.exit(main())
