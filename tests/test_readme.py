"""The README's promises: CI runs its test command verbatim, with every extra's tests, and the drop-in example runs."""

import re
import runpy
import sys
from pathlib import Path

import pytest
from scvc_testing import CI_ENV, require_extra

REPO = Path(__file__).resolve().parents[1]


def test_ci_runs_exactly_the_readme_test_command():
    readme = (REPO / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", readme, flags=re.S)
    test_cmd = next(b.strip() for b in blocks if "pytest" in b)
    ci_lines = [l for l in (REPO / ".ci" / "run").read_text().splitlines() if l and not l.startswith(("#", "set ", "cd ", "export "))]
    assert ci_lines == [test_cmd]


def test_ci_sets_ci_so_a_missing_extra_fails_its_tests():
    exports = re.findall(r"^export (\w+)=(\S+)", (REPO / ".ci" / "run").read_text(), flags=re.M)
    assert (CI_ENV, "1") in exports


@pytest.mark.parametrize("ci", ["", "1"], ids=["here", "in-ci"])
def test_a_missing_extra_skips_naming_its_install_command_and_fails_under_ci(ci, monkeypatch):
    monkeypatch.setitem(sys.modules, "diffusers", None)  # import diffusers now raises ImportError
    monkeypatch.setenv(CI_ENV, ci)
    with pytest.raises(pytest.fail.Exception if ci else pytest.skip.Exception) as outcome:
        require_extra("diffusers", "cosmos")
    message = str(outcome.value)
    assert "needs the cosmos extra" in message and 'pip install -e ".[cosmos]"' in message
    assert ("CI installs every extra" in message) == bool(ci)
    assert require_extra("json", "dev").dumps([1]) == "[1]"  # an importable module is returned, whatever CI says


def test_drop_in_example_trains(capsys):
    runpy.run_path(str(REPO / "examples" / "drop_in.py"), run_name="__main__")
    out = capsys.readouterr().out
    match = re.search(r"final supervised loss: (\S+), consistency: (\S+), lambda: (\S+)", out)
    supervised, consistency, lam = (float(x) for x in match.groups())
    assert lam == 2.0  # the ramp (2% of 20 steps) has finished
    assert supervised > 0 and consistency > 0 and supervised < float("inf")
