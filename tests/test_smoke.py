from pipeline.app.cli import main


def test_demo_runs(capsys):
    assert main(["demo", "--offline"]) == 0
    assert "EI =" in capsys.readouterr().out
