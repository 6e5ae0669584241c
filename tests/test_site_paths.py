"""Paths in a site file (dbc, eds, TLS files) resolve against the user's site file in every
command, whatever the working directory: `live` hands its pipeline child a copy of the site
file in a temporary folder, and the child must read the copy as the file itself."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from importlib import resources
from pathlib import Path

from pipeline.core.dbc import BRIDGEID_DBC
from pipeline.core.site.config import load_site

ROOT = Path(__file__).resolve().parents[1]
SITE = resources.files("pipeline.sites").joinpath("a2_span4.toml").read_text("utf-8")
CAN_DEVICE = """
[[devices]]
id = "node"
kind = "can"
interface = "virtual"
channel = "bridgeid-paths-{tag}"
dbc = "dbc/node.dbc"
rate_hz = 1000.0
[[devices.channels]]
message = "DISP_A"
signal = "Disp1"
name = "w:s4"
"""


def _site_dir(tmp_path: Path, tag: str) -> Path:
    site = tmp_path / "site"
    (site / "dbc").mkdir(parents=True)
    shutil.copy(BRIDGEID_DBC, site / "dbc" / "node.dbc")
    (site / "site.toml").write_text(SITE + CAN_DEVICE.format(tag=tag), encoding="utf-8")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    return elsewhere


def test_a_relative_dbc_resolves_against_the_site_file_not_the_working_directory(tmp_path):
    elsewhere = _site_dir(tmp_path, "load")
    cwd = os.getcwd()
    try:
        os.chdir(elsewhere)
        site = load_site("../site/site.toml")
        copy = tmp_path / "copy.toml"  # a copy elsewhere, read as the user's file
        copy.write_text(site.text, encoding="utf-8")
        as_user = load_site(copy, where=str(tmp_path / "site" / "site.toml"))
    finally:
        os.chdir(cwd)
    want = (tmp_path / "site" / "dbc" / "node.dbc").resolve()
    assert Path(site.devices[0].dbc).resolve() == want
    assert Path(as_user.devices[0].dbc).resolve() == want


def test_live_from_another_directory_finds_the_dbc_beside_the_site_file(tmp_path):
    """The pipeline child of `live` reads its copy of the site file as the user's file: the
    DBC is found (the run gets as far as acquiring from a bus where nobody sends)."""
    elsewhere = _site_dir(tmp_path, "live")
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline.app.cli", "live", "--config", "../site/site.toml",
         "--log-dir", "logs", "--timeout", "2", "--foxglove-port", "0"],
        check=False, cwd=elsewhere, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True,
        text=True, timeout=120)
    assert "not found" not in proc.stderr, proc.stderr
    assert "bridgeid live: acquiring from node (can)" in proc.stderr, proc.stderr
    # nothing was sent on the bus: exit 1 with the device's line, after a run that started
    assert proc.returncode == 1, proc.stderr
    assert "device 'node' delivered no valid sample" in proc.stderr


def test_simulate_from_another_directory_reads_the_site_with_its_dbc(tmp_path, monkeypatch):
    from pipeline.app.cli import main

    elsewhere = _site_dir(tmp_path, "simulate")
    monkeypatch.chdir(elsewhere)
    assert main(["simulate", "--config", "../site/site.toml", "--csv", "record.csv"]) == 0
    assert (elsewhere / "record.csv").stat().st_size > 0
