"""`scvc render --latents`: the codec config is read before any rendering, and a bad one is refused by name."""

from pathlib import Path

from scvc_lightning.commands.render import main

REPO = Path(__file__).resolve().parents[2]


def test_a_missing_codec_config_is_refused_before_rendering(tmp_path, capsys):
    code = main(["--config", str(REPO / "configs" / "render.yaml"), "--output-dir", str(tmp_path / "out"),
                 "--work-dir", str(tmp_path / "work"), "--latents", str(tmp_path / "nope.yaml"), "--no-progress"])
    assert code == 2
    assert "--latents" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_a_config_without_a_codec_is_refused(tmp_path, capsys):
    (tmp_path / "c.yaml").write_text("trainer: {max_steps: 1}\n")
    assert main(["--config", str(REPO / "configs" / "render.yaml"), "--output-dir", str(tmp_path / "out"),
                 "--latents", str(tmp_path / "c.yaml"), "--no-progress"]) == 2
    assert "found no codec" in capsys.readouterr().err
