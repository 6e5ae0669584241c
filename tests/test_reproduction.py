"""A log re-identified on another machine reproduces its results to rounding: OpenBLAS picks its
kernels by CPU, and they round differently (``replay.reidentify.REPRODUCED_RTOL``). Another
machine is stood in for by another kernel (``OPENBLAS_CORETYPE``, read when OpenBLAS loads: a
process of its own)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from dataclasses import replace
from importlib import resources
from pathlib import Path

import pytest

from pipeline.app.supervise import run_with_child_pipeline
from pipeline.core.site.config import parse_site
from pipeline.core.site.simulation import SensorErrors
from pipeline.sim.streams import passage_series
from replay.reader import open_log
from replay.reidentify import REPRODUCED_RTOL, compare_stages, reproduced

ROOT = Path(__file__).resolve().parent.parent
#: kernels every x86-64 CPU with AVX2 runs; elsewhere the machine's own (still a reproduction)
KERNELS = ["Sandybridge", "Haswell"] if platform.machine() in ("x86_64", "AMD64") else [""]


@pytest.fixture(scope="module")
def lagged_log(tmp_path_factory) -> Path:
    """One demo passage whose laser lags 20 ms, streamed through the child pipeline: the loop
    fits a time_lag, whose EI and σ come from a nonlinear fit (the stage rounding moves most)."""
    text = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
    text = text.replace("passages = 3", "passages = 1")
    site = parse_site(text, "<demo>")
    errors = {"s4": SensorErrors(noise_std=site.simulation.noise_std, lag=0.02)}
    series = passage_series(replace(site, simulation=replace(site.simulation,
                                                             sensor_errors=errors)))
    log_dir = tmp_path_factory.mktemp("lagged")
    child, _ = run_with_child_pipeline(site, text, signals=series.signals, log_dir=str(log_dir),
                                       passages=1, timeout=120.0)
    assert child.proc.returncode == 0, child.lines[-5:]
    loop = [r for r in child.results if r["stage"] == "diagnosis"]
    assert [e["name"] for e in loop[0]["effects"]] == ["time_lag"], loop
    (log,) = sorted(log_dir.glob("*.mcap"))
    return log


@pytest.mark.parametrize("kernel", KERNELS)
def test_a_loop_effect_reproduces_with_other_blas_kernels(lagged_log, tmp_path, kernel):
    out = tmp_path / "again.json"
    env = dict(os.environ, OPENBLAS_CORETYPE=kernel)
    run = subprocess.run(
        [sys.executable, "-c", "from pipeline.app.cli import main; raise SystemExit(main())",
         "identify", str(lagged_log), "--json", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "logged results reproduced: yes" in run.stdout, run.stdout
    again = json.loads(out.read_text())
    with open_log(lagged_log) as log:
        logged = [m.decoded for m in log.messages(kinds=["result"])]
    diffs = compare_stages(again, logged)
    assert set(diffs) == {"identify", "diagnosis"} and reproduced(diffs), diffs
    assert diffs["identify"] <= REPRODUCED_RTOL["identify"]
    assert [e["name"] for r in again if r["stage"] == "diagnosis" for e in r["effects"]] == [
        "time_lag"]
