"""bridgeid series: a simulated campaign of 20 passages with axle-hit channels (speeds varying,
EI following a daily temperature cycle) through the local process pool and through a Dask
cluster on loopback; failed rows recorded; MCAP logs in the manifest; manifest errors."""

from __future__ import annotations

import csv
import json
import re
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from pipeline.app.cli import main
from replay.reidentify import REPRODUCED_RTOL
from tests.support.campaign import write_campaign
from tests.support.scenarios import EI_TRUE

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "recordings" / "demo-golden.mcap"
N = 20
ALPHA = -0.004  # EI = EI₀ (1 + α (T − 20 °C))


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """20 simulated passages, a record that cannot be read and a log of another site."""
    d = tmp_path_factory.mktemp("campaign")
    site, manifest, truth = write_campaign(d, N, seed=5, alpha=ALPHA)
    (d / "bad.csv").write_text("t,w:s1\n0.0,1e-3\n0.01,nan\n", encoding="utf-8")
    with manifest.open("a", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["bad.csv", "2026-06-01T12:00:00Z", "T", ""])
        w.writerow([str(GOLDEN), "", "", ""])
    return d, site, manifest, {p.file: p for p in truth}


@pytest.fixture(scope="module")
def local_run(campaign):
    d, site, manifest, _ = campaign
    out = d / "local.json"
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["series", str(manifest), "--config", str(site), "--json", str(out),
                   "--report", str(d / "report"), "--workers", "2"])
    assert rc == 0
    import multiprocessing

    assert not multiprocessing.active_children()  # the pool's workers are gone
    return buf.getvalue(), json.loads(out.read_text())


def _check_series(js: dict, truth: dict, *, diagnosed: bool) -> dict:
    passages = js["passages"]
    ok = [p for p in passages if p["status"] == "ok"]
    failed = [p for p in passages if p["status"] == "failed"]
    assert len(ok) == N and js["series"]["n_failed"] == 2 and js["series"]["n_passages"] == N + 2
    bad = next(p for p in failed if p["file"] == "bad.csv")
    assert "bad.csv" in bad["reason"] and bad["line"] == N + 2
    log = next(p for p in failed if p["file"].endswith(".mcap"))
    assert "the log is of site 'a2-demo', the campaign of 'loop-test'" in log["reason"]
    for p in ok:
        tr = truth[p["file"]]
        assert abs(p["speed"] / tr.speed - 1) < 0.01, (p["file"], p["speed"], tr.speed)
        assert p["axle_hits"][0]["detectors"] == ["1", "2"]
        assert p["T"] is not None and p["T_source"] in ("manifest", "mean of T:air")
        assert ("EI_after" in p) is diagnosed
    s = js["series"]
    c = s["combined"]
    true_slope = ALPHA * EI_TRUE
    slope, sd = c["params"]["slope"], c["params_std"]["slope"]
    print(f"\n{'diagnosed' if diagnosed else 'identified'}: slope {slope:.4e} ± {sd:.2e} "
          f"(true {true_slope:.4e}), EI(20 °C) {c['EI_ref']:.5e} ± {c['EI_ref_std']:.2e}, "
          f"scatter {c['scatter_raw']:.3%} → {c['scatter_corrected']:.3%}, "
          f"p = {c['criterion']['p_value']:.2g}")
    assert s["covariate"] == "temperature" and c["significant"]
    assert abs(slope - true_slope) < 3 * sd
    assert abs(c["EI_ref"] - EI_TRUE) < max(3 * c["EI_ref_std"], 0.005 * EI_TRUE)
    assert 0 <= c["scatter_corrected"] < c["scatter_raw"] / 3
    assert set(s["per_sensor"]) == {"s1", "s2", "s3"}
    assert all(t["significant"] for t in s["per_sensor"].values())
    return {p["file"]: p for p in ok}


def test_series_on_a_local_process_pool(campaign, local_run):
    d, _, _, truth = campaign
    text, js = local_run
    _check_series(js, truth, diagnosed=True)
    assert re.search(r"combined +against temperature: EI\(20 °C\) = .*scatter "
                     r"\d\.\d+% → \d\.\d+%", text)
    assert f"series: {N} passages identified, 2 failed" in text
    assert "FAILED: " in text
    md = (d / "report" / "report.md").read_text()
    assert "| combined |" in md and "ei_temperature.png" in md
    assert (d / "report" / "ei_time.png").stat().st_size > 0
    assert (d / "report" / "ei_temperature.png").stat().st_size > 0


def test_series_on_a_dask_cluster_gives_the_same_identifications(campaign, local_run):
    distributed = pytest.importorskip("distributed")
    d, site, manifest, truth = campaign
    out = d / "dask.json"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        rc = main(["series", str(manifest), "--config", str(site), "--json", str(out),
                   "--scheduler", cluster.scheduler_address, "--no-diagnose"])
    assert rc == 0
    dask = _check_series(json.loads(out.read_text()), truth, diagnosed=False)
    local = {p["file"]: p for p in local_run[1]["passages"] if p["status"] == "ok"}
    for name, p in dask.items():
        assert p["EI"] == pytest.approx(local[name]["EI_before"], rel=1e-9)
        assert p["speed"] == local[name]["speed"]


def test_a_series_of_logged_passages(tmp_path, capsys):
    manifest = tmp_path / "logs.csv"
    manifest.write_text(f"file,start,vehicle,T\n{GOLDEN},,,\n", encoding="utf-8")
    out = tmp_path / "logs.json"
    assert main(["series", str(manifest), "--config", str(ROOT / "pipeline/sites/demo.toml"),
                 "--json", str(out), "--workers", "1", "--no-diagnose"]) == 0
    js = json.loads(out.read_text())
    expected = [r for r in json.loads((ROOT / "recordings/demo-golden.expected.json")
                                      .read_text()) if r["stage"] == "identify"]
    # The golden log was recorded on another machine: the same to rounding.
    np.testing.assert_allclose([p["EI"] for p in js["passages"]], [r["EI"] for r in expected],
                               rtol=REPRODUCED_RTOL["identify"], atol=0)
    assert [p["passage"] for p in js["passages"]] == [1, 2, 3]
    # Each passage's time is its window's onset, on the recording's (UTC) clock.
    days = [datetime.fromtimestamp(r["window_ns"]["onset"] / 1e9, tz=UTC).strftime("%Y-%m-%dT")
            for r in expected]
    assert all(p["vehicle"] == "T1" and p["time"].startswith(day)
               for p, day in zip(js["passages"], days))
    assert js["series"]["combined"] is None
    assert "a trend needs at least 4" in capsys.readouterr().out


@pytest.mark.parametrize("rows, where", [
    ("file,start,vehicle,speed\n", "row 1, column 4: unknown column 'speed'"),
    ("file,vehicle\n", "row 1: missing column(s) start"),
    ("file,start,vehicle\nnone.csv,2026-06-01T08:00:00Z,T\n",
     "row 2, column 'file': 'none.csv': no such file"),
    ("file,start,vehicle\n{rec},2026-06-01T08:00:00Z,X\n",
     "row 2, column 'vehicle': 'X' is not a [[vehicles]] id"),
    ("file,start,vehicle\n\n{rec},2026-06-01T08:00:00,T\n",
     "row 3, column 'start': '2026-06-01T08:00:00' has no UTC offset"),
    ("file,start,vehicle\n{rec},yesterday,T\n", "row 2, column 'start': 'yesterday' is not"),
    ("file,start,vehicle,T\n{rec},2026-06-01T08:00:00Z,T,warm\n",
     "row 2, column 'T': not a number: 'warm'"),
])
def test_a_bad_manifest_row_is_one_line_naming_manifest_row_and_column(tmp_path, capsys, rows,
                                                                       where):
    site, _, truth = write_campaign(tmp_path / "c", 1)
    manifest = tmp_path / "m.csv"
    manifest.write_text(rows.format(rec=tmp_path / "c" / truth[0].file), encoding="utf-8")
    assert main(["series", str(manifest), "--config", str(site), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"bridgeid: error: {manifest}: ") and where in err
    assert len(err.splitlines()) == 1


def test_too_small_sigmas_do_not_make_a_trend_out_of_noise():
    """EI scattering 1 % with no trend, σ given 100× too small: the ΔBIC criterion before
    called a trend; the scale-free F-test does not."""
    import numpy as np

    from pipeline.loop.trend import fit_environmental_trend

    rng = np.random.default_rng(11)
    called = []
    for _ in range(20):
        EI = EI_TRUE * (1 + 0.01 * rng.standard_normal(24))
        fit = fit_environmental_trend(EI, np.full(24, 1e-4 * EI_TRUE),
                                      temperature=rng.uniform(5, 25, 24))
        called.append((fit.delta_bic > 10, fit.significant))
    print(f"\nnoise with σ 100× too small, 20 series: ΔBIC > 10 in {sum(b for b, _ in called)}, "
          f"F-test significant in {sum(f for _, f in called)}")
    assert sum(b for b, _ in called) >= 15
    assert sum(f for _, f in called) <= 1


def test_a_kept_trend_always_reduces_a_scatter_that_is_never_negative():
    import numpy as np

    from pipeline.loop.trend import fit_environmental_trend

    rng = np.random.default_rng(12)
    kept = 0
    for _ in range(200):
        n = int(rng.integers(4, 30))
        T = rng.uniform(-10, 35, n)
        sd = EI_TRUE * 10 ** rng.uniform(-4, -1.5, n)  # σ spread over 2.5 decades
        EI = EI_TRUE * (1 + rng.uniform(-0.01, 0.01) * (T - 20)) + sd * rng.standard_normal(n)
        for kw in ({"temperature": T}, {"hours": rng.uniform(0, 24, n)}):
            fit = fit_environmental_trend(EI, sd, **kw)
            assert fit.scatter_raw >= 0 and fit.scatter_corrected >= 0
            if fit.significant:
                kept += 1
                assert fit.scatter_corrected < fit.scatter_raw
            else:
                assert fit.scatter_corrected == fit.scatter_raw
    assert kept > 50


def _restrained_log(d: Path) -> tuple[Path, Path, float]:
    """A log of three passages over a span declared pinned whose ends are restrained, streamed
    as 50-sample blocks into an MCAP log the way the pipeline logs them; its site file."""
    from pipeline.core.block import SampleBlock
    from pipeline.core.site.config import parse_site
    from pipeline.service.recorder import LoggingSettings, McapRecorder
    from pipeline.sim.streams import passage_series
    from tests.support.scenarios import SPAN, site_toml

    k_r = 0.75 * EI_TRUE / SPAN
    sim = ("\n[simulation]\nrate_hz = 100.0\npre = 5.0\nnoise_std = 5e-5\npassages = 3\n"
           "interval = 25.0\nseed = 3\n")
    text = site_toml() + sim
    true = parse_site(site_toml(supports=[{"x": 0.0, "kind": "pin", "k_r": k_r},
                                          {"x": SPAN, "kind": "pin", "k_r": k_r}]) + sim, "<true>")
    signals = passage_series(true).signals
    t0, step, n = 1_800_000_000_000_000_000, 10_000_000, len(signals["w:s1"])
    with McapRecorder(d / "logs", "loop-test", text, "0.1.0", LoggingSettings()) as rec:
        for k, a in enumerate(range(0, n - 49, 50)):
            for ch in ("w:s1", "w:s2", "w:s3"):
                rec.write_block(SampleBlock(ch, t0 + a * step, 100.0, signals[ch][a:a + 50], k),
                                log_time_ns=t0 + (a + 50) * step)
        path = rec.current_path
    site = d / "site.toml"
    site.write_text(text, encoding="utf-8")
    return Path(path), site, k_r


def test_the_passages_of_a_log_join_the_campaign_fit(tmp_path):
    log, site, k_r = _restrained_log(tmp_path)
    manifest = tmp_path / "logs.csv"
    manifest.write_text(f"file,start,vehicle,T\n{log},,,\n", encoding="utf-8")
    out = tmp_path / "logs.json"
    assert main(["series", str(manifest), "--config", str(site), "--json", str(out),
                 "--workers", "1"]) == 0
    js = json.loads(out.read_text())
    cf = js["series"]["campaign"]
    assert cf["shared_effects"] == ["rotational_restraint"], cf
    assert [p["label"] for p in cf["passages"]] == [f"row 2 passage {i}" for i in (1, 2, 3)]
    (q,) = cf["params"]
    assert abs(q["value"] - k_r) < 4 * q["std"], (q, k_r)
    for p in js["passages"]:
        assert abs(p["EI_joint"] - EI_TRUE) < 3 * p["EI_joint_std"], p
        assert "_campaign_passage" not in p
