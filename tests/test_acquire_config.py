"""Device configuration: validation errors name the file, the key path and the reason."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from acquire import registry
from acquire.can.adapter import CanAdapter
from acquire.registry import make_adapter
from acquire.serial.adapter import SerialAdapter
from pipeline.core.errors import ConfigError, DeviceError
from pipeline.core.site.devices import (
    DEFAULT_DBC,
    load_devices_toml,
    parse_devices,
)

GOOD = """
[[devices]]
id = "laser4"
kind = "serial"
port = "/dev/ttyUSB0"
baudrate = 115200
protocol = "keyence"
rate_hz = 1000.0
block_size = 100
[[devices.channels]]
name = "w:s4"
scale = 0.001
offset = 0.0
range = [-0.5, 0.5]
head = 0
[[devices.channels]]
name = "w:s5"
scale = 0.001
head = 1

[[devices]]
id = "can0"
kind = "can"
interface = "socketcan"
channel = "can0"
bitrate = 500000
rate_hz = 1000
bus_options = { receive_own_messages = false }
[[devices.channels]]
message = "DISP_A"
signal = "Disp1"
name = "w:s1"
scale = 0.001
[[devices.channels]]
message = "LOAD_T1A"
signal = "Axle1"
name = "F:T1a1"
scale = 1000.0
[[devices.channels]]
message = "AXLE_HIT"
signal = "Detector"
name = "axle:det"
"""


def _devices(text: str) -> list[dict]:
    return tomllib.loads(text)["devices"]


def test_good_config_parses():
    laser, can0 = parse_devices(_devices(GOOD), "site.toml")
    assert (laser.id, laser.kind, laser.protocol, laser.rate_hz, laser.block_size) == \
        ("laser4", "serial", "keyence", 1000.0, 100)
    assert laser.channels[0].range == (-0.5, 0.5) and laser.channels[1].head == 1
    assert laser.channels[0].units == "m"
    assert (can0.interface, can0.can_channel, can0.bitrate, can0.dbc) == \
        ("socketcan", "can0", 500000, DEFAULT_DBC)
    assert can0.channels[1].units == "N" and can0.channels[2].is_event
    assert can0.bus_options == {"receive_own_messages": False}
    assert isinstance(make_adapter(laser), SerialAdapter)
    assert isinstance(make_adapter(can0), CanAdapter)


def test_load_devices_toml_names_the_file(tmp_path):
    p = tmp_path / "site.toml"
    p.write_text(GOOD.replace("scale = 0.001\noffset", "scale = \"big\"\noffset"))
    with pytest.raises(ConfigError) as err:
        load_devices_toml(p)
    msg = str(err.value)
    assert str(p) in msg and "devices[0].channels[0].scale" in msg and "expected a number" in msg
    p.write_text("[[devices]\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_devices_toml(p)


@pytest.mark.parametrize("old, new, key, reason", [
    ('baudrate = 115200', 'baudrate = 115200\nparity = "N"', "devices[0].parity", "unknown key"),
    ('head = 1', 'head = 1\ngain = 2', "devices[0].channels[1].gain", "unknown key"),
    ('rate_hz = 1000.0', 'rate_hz = "fast"', "devices[0].rate_hz", "expected a number"),
    ('rate_hz = 1000.0', 'rate_hz = -1.0', "devices[0].rate_hz", "must be > 0"),
    ('rate_hz = 1000.0', '', "devices[0].rate_hz", "missing required key"),
    ('block_size = 100', 'block_size = true', "devices[0].block_size", "expected an integer"),
    ('protocol = "keyence"', 'protocol = "modbus"', "devices[0].protocol", "unknown protocol"),
    ('kind = "serial"', 'kind = "usb"', "devices[0].kind", "unknown kind"),
    ('range = [-0.5, 0.5]', 'range = [0.5, -0.5]', "devices[0].channels[0].range", "lo < hi"),
    ('head = 1', 'head = 0', "devices[0].channels[1].head", "already used"),
    ('name = "w:s5"', 'name = "s5"', "devices[0].channels[1].name", "'<quantity>:<id>'"),
    ('name = "w:s5"', 'name = "w:s4"', "devices[0].channels[1].name", "duplicate channel"),
    ('signal = "Disp1"', 'signal = "Disp9"', "devices[1].channels[0].signal", "no signal"),
    ('message = "LOAD_T1A"', 'message = "NOPE"', "devices[1].channels[1].message",
     "no message"),
    ('channel = "can0"', '', "devices[1].channel", "missing required key"),
    ('bitrate = 500000', 'bitrate = 5e5', "devices[1].bitrate", "expected an integer"),
    ('bitrate = 500000', 'bitrate = 500000\ndbc = "missing.dbc"', "devices[1].dbc",
     "not found"),
    ('id = "can0"', 'id = "laser4"', "devices[1].id", "duplicate device id"),
])
def test_config_errors_name_file_key_and_reason(old, new, key, reason):
    assert old in GOOD
    with pytest.raises(ConfigError) as err:
        parse_devices(_devices(GOOD.replace(old, new, 1)), "/etc/bridge/site.toml")
    msg = str(err.value)
    assert msg.startswith("/etc/bridge/site.toml: ")
    assert key in msg, msg
    assert reason in msg, msg


def test_channel_fed_twice_across_devices_is_an_error():
    text = GOOD.replace('name = "w:s1"', 'name = "w:s4"')
    with pytest.raises(ConfigError, match=r"devices\[1\].channels: channel 'w:s4' is also fed"):
        parse_devices(_devices(text), "site.toml")


def test_relative_dbc_resolved_against_config_dir(tmp_path):
    (tmp_path / "my.dbc").write_text(Path(DEFAULT_DBC).read_text())
    text = GOOD.replace('bitrate = 500000', 'bitrate = 500000\ndbc = "my.dbc"')
    _, can0 = parse_devices(_devices(text), str(tmp_path / "site.toml"))
    assert can0.dbc == str(tmp_path / "my.dbc")


def test_sim_kinds_need_signals():
    text = GOOD.replace('kind = "serial"\nport = "/dev/ttyUSB0"\n', 'kind = "sim_serial"\n')
    laser, _ = parse_devices(_devices(text), "site.toml")
    with pytest.raises(ConfigError, match="needs signals"):
        make_adapter(laser)
    laser_real, _ = parse_devices(_devices(GOOD), "site.toml")
    with pytest.raises(ConfigError, match="only for sim_"):
        make_adapter(laser_real, {"w:s4": [0.0]})


def test_registry_missing_dependency_names_the_module():
    registry.register("fancy", "acquire.no_such_backend_module:Fancy")
    try:
        with pytest.raises(DeviceError, match="needs module 'acquire.no_such_backend_module'"):
            registry.adapter_class("fancy")
    finally:
        registry._REGISTRY.pop("fancy")
    with pytest.raises(DeviceError, match="unknown device kind 'nope'"):
        registry.adapter_class("nope")
    assert set(registry.kinds()) >= {"serial", "can", "sim_serial", "sim_can"}
