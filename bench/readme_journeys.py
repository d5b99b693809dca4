"""Run the README's journeys as a user would: each bash block of README.md whose first line is
`# journey: NAME` runs, in README order, as one bash script (`set -euo pipefail`) in a fresh clone of this
repository (HEAD), with this environment's commands on the PATH. Fails (exit 1) when a command of a journey
fails, and names it; prints each journey's output and time.

The flight journey's figures are checked against the goals `docs/tracking.md` states (the fused track's
median <= 15 m with >= 95 % of the frames within 50 m).

Usage: python bench/readme_journeys.py [--work DIR] [--only NAME ...] [--json OUT]
(DIR keeps the clone and what the journeys build: a second run starts afresh.)
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
FUSED_ROW = re.compile(r"^fused\s+median\s+([\d.]+) m .* 50 m\s+([\d.]+)%", re.M)


def journeys(readme: str) -> dict[str, str]:
    """{name: the block's commands} of the README's `# journey: NAME` blocks, in order."""
    found = {}
    for block in re.findall(r"```bash\n(.*?)```", readme, flags=re.S):
        first = block.splitlines()[0]
        if match := re.match(r"# journey: ([\w -]+?)(?: \(|$)", first):
            found[match.group(1).strip()] = block
    return found


def run_journey(name: str, commands: str, clone: Path) -> dict:
    env = os.environ | {"PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    started = time.perf_counter()
    done = subprocess.run(
        ["bash", "-c", "set -euo pipefail -x\n" + commands],
        cwd=clone,
        env=env,
        capture_output=True,
        text=True,
    )
    return {
        "name": name,
        "returncode": done.returncode,
        "seconds": round(time.perf_counter() - started, 1),
        "stdout": done.stdout,
        "stderr_tail": done.stderr[-4000:],
    }


def check_flight(result: dict) -> list[str]:
    """The fused row asa-track printed, against the goals of docs/tracking.md."""
    match = FUSED_ROW.search(result["stdout"])
    if match is None:
        return ["asa-track printed no fused row"]
    median, within_50 = float(match.group(1)), float(match.group(2))
    result["fused"] = {"median_m": median, "MA@50m": within_50}
    return [] if median <= 15 and within_50 >= 95 else [f"fused median {median} m, {within_50} % within 50 m"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, help="folder for the clone (default: a temporary one)")
    parser.add_argument("--only", action="append", help="run only these journeys (in README order)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="journeys-"))
    clone = work / "clone"
    shutil.rmtree(clone, ignore_errors=True)
    subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True)
    results, failures = [], []
    for name, commands in journeys((clone / "README.md").read_text()).items():
        if args.only and name not in args.only:
            continue
        result = run_journey(name, commands, clone)
        results.append(result)
        print(f"## {name}: exit {result['returncode']} in {result['seconds']} s\n{result['stdout']}")
        if result["returncode"] != 0:
            failures.append(f"{name}: exit {result['returncode']}\n{result['stderr_tail']}")
        elif name == "flight":
            failures += [f"{name}: {problem}" for problem in check_flight(result)]
    if args.json:
        args.json.write_text(json.dumps({"journeys": results, "failures": failures}, indent=2) + "\n")
    for failure in failures:
        print(f"FAILED {failure}", file=sys.stderr)
    return 1 if failures or not results else 0


if __name__ == "__main__":
    raise SystemExit(main())
