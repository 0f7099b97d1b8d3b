"""The README's promises: CI runs its test command verbatim, and the drop-in example runs."""

import re
import runpy
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_ci_runs_exactly_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", readme, flags=re.S)
    test_cmd = next(b.strip() for b in blocks if "pytest" in b)
    ci_lines = [l for l in (REPO / ".ci" / "run").read_text().splitlines() if l and not l.startswith(("#", "set ", "cd ", "export "))]
    assert ci_lines == [test_cmd]


def test_drop_in_example_trains(capsys):
    runpy.run_path(str(REPO / "examples" / "drop_in.py"), run_name="__main__")
    out = capsys.readouterr().out
    match = re.search(r"final supervised loss: (\S+), consistency: (\S+), lambda: (\S+)", out)
    supervised, consistency, lam = (float(x) for x in match.groups())
    assert lam == 2.0  # the ramp (2% of 20 steps) has finished
    assert supervised > 0 and consistency > 0 and supervised < float("inf")
