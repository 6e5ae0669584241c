"""Records no bridge can have: flat, reversed, absurdly large or small channels are a
clear refusal naming the channel, never a traceback, an overflow or an EI of ±inf.

One clean simulated passage (20 m span, 200 Hz, 10 µm noise) is identified; then its
displacement is replaced by zeros, reversed in sign, multiplied by 1e300 or 1e-300, or set to
pure noise, and each goes through ``identify_passage`` and the command line.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.app.cli import main as cli_main
from pipeline.core.csvdata import write_csv
from pipeline.core.errors import DataError, IdentifiabilityError
from pipeline.core.site.config import parse_site
from pipeline.identification.record import identify_passage
from pipeline.sim.scenario import SimulationOptions, simulate_site

SITE = """
[site]
name = "short"
[structure]
spans = [20.0]
mass_per_length = 5000.0
EI_design = 5e9
damping_ratio = 0.02
elements_per_span = 10
[[sensors]]
id = "s1"
x = 10.0
quantity = "displacement"
[[vehicles]]
id = "T"
speed = 10.0
entry_time = 2.0
[[vehicles.axles]]
id = "a1"
load = 100000.0
offset = 0.0
"""


@pytest.fixture(scope="module")
def passage():
    site = parse_site(SITE, "<short>")
    rec = simulate_site(site, SimulationOptions(rate_hz=200.0, pre=3.0, noise_std=1e-5, seed=3))
    return site, rec.t, dict(rec.channels)


def test_the_clean_passage_is_identified(passage):
    site, t, ch = passage
    assert identify_passage(site, t, ch).EI == pytest.approx(5e9, rel=0.01)


@pytest.mark.parametrize("change,error,needle", [
    (lambda w, rng: np.zeros_like(w), IdentifiabilityError, "every response channel is zero"),
    (lambda w, rng: -w, IdentifiabilityError, "opposite sign"),
    (lambda w, rng: 1e-5 * rng.standard_normal(w.size), IdentifiabilityError,
     "not distinguishable from their noise"),
    (lambda w, rng: w * 1e-300, IdentifiabilityError, "outside anything a bridge can be"),
    (lambda w, rng: w * 1e300, DataError, "beyond the physical limit ±10 m"),
    (lambda w, rng: np.full_like(w, 1e300), DataError, "beyond the physical limit"),
])
def test_a_record_no_bridge_can_have_is_refused_by_name(passage, tmp_path, capsys, change, error,
                                                         needle):
    site, t, ch = passage
    rng = np.random.default_rng(8)
    bad = {**ch, "w:s1": change(np.asarray(ch["w:s1"]), rng)}
    with pytest.raises(error, match=needle) as err:
        identify_passage(site, t, bad)
    assert "w:s1" in str(err.value)
    # the command line, with and without the loop: exit 2, one line, no traceback
    cfg = tmp_path / "site.toml"
    cfg.write_text(SITE)
    csv = tmp_path / "rec.csv"
    write_csv(csv, t, bad)
    for extra in ([], ["--no-diagnose"]):
        capsys.readouterr()
        assert cli_main(["identify", str(csv), "--config", str(cfg), *extra]) == 2
        err_text = capsys.readouterr().err
        assert needle in err_text and "Traceback" not in err_text, err_text


@pytest.mark.parametrize("factor,ratio", [(1e3, "0.001 ×"), (1e-6, "1e+06 ×")])
def test_an_EI_far_from_the_design_is_identified_with_a_loud_warning(passage, tmp_path, capsys,
                                                                     factor, ratio):
    """mm read as m (1e3) or µm read as m (1e-6): a possible EI, far from the design — a
    warning naming units and scale, exit 0, and 3 with --strict."""
    site, t, ch = passage
    bad = {**ch, "w:s1": np.asarray(ch["w:s1"]) * factor}
    res = identify_passage(site, t, bad)
    assert res.EI == pytest.approx(5e9 / factor, rel=0.01)
    assert len(res.warnings) == 1 and ratio in res.warnings[0]
    assert "units and scale" in res.warnings[0] and "mm read as m" in res.warnings[0]
    assert res.to_json()["warnings"] == res.warnings
    cfg = tmp_path / "site.toml"
    cfg.write_text(SITE)
    csv = tmp_path / "rec.csv"
    write_csv(csv, t, bad)
    for extra, status in (([], 0), (["--strict"], 3)):
        capsys.readouterr()
        assert cli_main(["identify", str(csv), "--config", str(cfg), "--no-diagnose",
                         *extra]) == status
        out = capsys.readouterr()
        assert "WARNING: implausible EI" in out.out and "WARNING: implausible EI" in out.err


def test_a_vehicle_declared_outside_the_record_is_named(passage):
    from dataclasses import replace

    site, t, ch = passage
    late = replace(site, vehicles=(replace(site.vehicles[0], entry_time=1000.0),))
    with pytest.raises(DataError, match=r"from 1000 s .* outside the record \(-3 … "):
        identify_passage(late, t, ch)


def test_a_speed_in_km_h_is_not_taken_for_a_reversed_channel():
    """On the seed's five-span bridge, 20 km/h written as 20 (m/s) places the window so that
    the integral over it has the wrong sign: the advice is the speed, not a negative scale,
    which is kept for a record that really is reversed."""
    from pathlib import Path

    import pipeline

    text = (Path(pipeline.__file__).parent / "sites" / "a2_span4.toml").read_text()
    assert text.count("speed = 5.5556") == 2
    site = parse_site(text, "a2.toml")
    rec = simulate_site(site, SimulationOptions(rate_hz=100.0, pre=5.0, noise_std=2e-5, seed=1))
    ch = dict(rec.channels)
    wrong = parse_site(text.replace("speed = 5.5556", "speed = 20.0"), "a2.toml")
    with pytest.raises(IdentifiabilityError, match="opposite sign") as err:
        identify_passage(wrong, rec.t, ch)
    assert "speed" in str(err.value) and "negative scale" not in str(err.value)
    with pytest.raises(IdentifiabilityError, match="opposite sign") as err:
        identify_passage(site, rec.t, {**ch, "w:s4": -np.asarray(ch["w:s4"])})
    assert "a reversed channel needs a negative scale" in str(err.value)
