"""One configuration: every section of the site file is validated when the file is read, into
typed settings, by the same rules whichever command reads it."""

from __future__ import annotations

import pytest

from pipeline.app.cli import main
from pipeline.core.errors import ConfigError
from pipeline.core.site.config import parse_site
from pipeline.core.site.devices import DeviceSpec
from pipeline.core.site.logs import LoggingSettings
from pipeline.core.site.simulation import SimulationOptions
from pipeline.core.transport import ZenohSettings

CAN_DEVICE = """
[[devices]]
id = "can0"
kind = "can"
interface = "virtual"
channel = "x"
rate_hz = 100.0
dbc = "missing.dbc"
[[devices.channels]]
message = "DISP_A"
signal = "Disp1"
name = "w:m1"
scale = 0.001
"""


def test_every_section_is_typed(two_span_text):
    text = two_span_text + '\n[zenoh]\nlisten = ["tcp/127.0.0.1:7447"]\n[logging]\n' \
        'compression = "lz4"\n[simulation]\nseed = 3\n'
    site = parse_site(text, "site.toml")
    assert isinstance(site.zenoh, ZenohSettings) and site.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert isinstance(site.logging, LoggingSettings) and site.logging.compression == "lz4"
    assert isinstance(site.simulation, SimulationOptions) and site.simulation.seed == 3
    bare = parse_site(two_span_text, "site.toml")
    assert bare.zenoh is None and bare.logging == LoggingSettings() and bare.devices == ()


@pytest.mark.parametrize("section, needle", [
    ('[zenoh]\nlisten = ["tcp/0.0.0.0:7447"]\n', "wildcard"),
    ('[zenoh]\nmod = "peer"\n', "mod"),
    ('[logging]\ncompresion = "zstd"\n', "compresion"),
    ('[simulation]\nrate = 200.0\n', "rate"),
    ('[[devices]]\nid = "l1"\nkind = "serial"\n', "devices[0]"),
])
def test_a_typo_in_any_section_is_refused_when_the_file_is_read(two_span_text, section, needle):
    with pytest.raises(ConfigError, match="site.toml") as err:
        parse_site(two_span_text + "\n" + section, "site.toml")
    assert needle in str(err.value)


def test_identify_reports_a_typo_in_the_zenoh_table(tmp_path, two_span_text, capsys):
    """`identify` never opens a session, yet a mistyped [zenoh] is reported (exit 2)."""
    site = tmp_path / "site.toml"
    site.write_text(two_span_text)
    record = tmp_path / "record.csv"
    assert main(["simulate", "--config", str(site), "--csv", str(record)]) == 0
    site.write_text(two_span_text + '\n[zenoh]\nlisten = ["tcp/127.0.0.1"]\n')
    assert main(["identify", str(record), "--config", str(site), "--no-diagnose"]) == 2
    err = capsys.readouterr().err
    assert str(site) in err and "listen" in err


def test_files_named_by_a_stored_site_are_checked_only_where_it_is_used(two_span_text):
    """A site file read back from a log may name a DBC that only the field laptop has: the
    keys are still validated, the file is not required."""
    with pytest.raises(ConfigError, match="DBC file .* not found"):
        parse_site(two_span_text + CAN_DEVICE, "/field/site.toml")
    site = parse_site(two_span_text + CAN_DEVICE, "/field/site.toml", check_files=False)
    (dev,) = site.devices
    assert isinstance(dev, DeviceSpec) and dev.dbc == "/field/missing.dbc"
    with pytest.raises(ConfigError, match="scale"):
        parse_site(two_span_text + CAN_DEVICE.replace("scale = 0.001", "scale = 'x'"),
                   "/field/site.toml", check_files=False)
