"""`scvc verify ...`: tables, --json, and the exit status."""

import json

import pytest

from scvc_lightning.cli import main as scvc_main
from scvc_lightning.verify import shrinkage
from scvc_lightning.commands.verify import main


def test_tier1_json_and_table(capsys):
    assert main(["shrinkage", "--tier", "1", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["passed"] is True
    for cell in payload["cells"]:
        assert {"tier", "rho", "lambda", "measured", "predicted"} <= cell.keys() and cell["tier"] == 1
    assert scvc_main(["verify", "shrinkage", "--tier", "1"]) == 0
    out = capsys.readouterr().out
    assert "0.1111111111" in out and out.rstrip().endswith("PASS")


def test_a_cell_off_its_law_gives_a_non_zero_exit(monkeypatch, capsys):
    monkeypatch.setattr(shrinkage, "pointwise_shrinkage", lambda lam: 1.0 / (1.0 + 2.0 * lam))
    assert main(["shrinkage", "--tier", "1"]) == 1
    assert "FAIL" in capsys.readouterr().out


def test_usage_errors(capsys):
    assert main(["shrinkage", "--tier", "1", "--quick"]) == 2
    with pytest.raises(SystemExit):
        main(["shrinkage", "--tier", "3"])
    assert main(["noise-pairing", "--ckpt", "model.ckpt"]) == 2
    assert "--shards" in capsys.readouterr().err


def test_noise_pairing_synthetic_json(capsys):
    assert main(["noise-pairing", "--synthetic", "--num-draws", "64", "--sigmas", "0.1", "1.0", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert [r["sigma"] for r in payload["results"]] == [0.1, 1.0]
    for r in payload["results"]:
        assert r["agrees"] and r["two_trace_cov"] > 0 and r["independent"] > r["shared"]


@pytest.mark.parametrize("name", ["edm", "rectified_flow"])
def test_tier1_under_each_parameterisation(name, capsys):
    assert main(["shrinkage", "--tier", "1", "--preconditioning", name, "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["passed"] is True and payload["preconditioning"] == name and len(payload["cells"]) == 12
    assert scvc_main(["verify", "shrinkage", "--tier", "1", "--preconditioning", name]) == 0
    out = capsys.readouterr().out
    assert f"loss weight w(sigma) of the {name} parameterisation" in out and out.rstrip().endswith("PASS")
    assert main(["shrinkage", "--tier", "2", "--quick", "--preconditioning", "rectified_flow"]) == 2
