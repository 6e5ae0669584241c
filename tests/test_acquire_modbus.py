"""Modbus adapter: pymodbus's own server as the slave, TCP on 127.0.0.1 and RTU on ptys; the
register codec; the site-file keys of kind "modbus" and their errors."""

from __future__ import annotations

import socket
from dataclasses import replace

import numpy as np
import pytest

from acquire.modbus.adapter import ModbusAdapter
from acquire.modbus.simulated import SimulatedModbusSlave, register_words
from acquire.registry import make_adapter
from pipeline.core.errors import ConfigError, DeviceError
from pipeline.core.site.devices import parse_devices
from pipeline.core.site.modbus import DATA_TYPES, Register, decode, encode, read_plan
from tests.support.adapters import Collected, collect, no_leaks


@pytest.fixture(autouse=True)
def _leak_check():
    with no_leaks():
        yield


def _device(transport: str = "tcp", poll_hz: float = 100.0, **extra) -> dict:
    dev = {"id": "logger", "kind": "modbus", "poll_hz": poll_hz, "block_size": 20, "unit": 3,
           "timeout_s": 0.5,
           "channels": [
               {"name": "w:s1", "address": 10, "data_type": "float32", "unit": "mm",
                "word_order": "little", "range": [-0.01, 0.01]},
               {"name": "w:s2", "address": 0, "register": "input", "data_type": "int16",
                "scale": 1e-6},
               {"name": "e:g1", "address": 12, "data_type": "uint32", "unit": "µm/m"}]}
    dev.update({"host": "127.0.0.1", "port": 1} if transport == "tcp" else
               {"port": "/dev/null", "baudrate": 115200})
    dev.update(extra)
    return dev


def _spec(transport: str = "tcp", **extra):
    return parse_devices([_device(transport, **extra)], "site.toml")[0]


def _signals(n: int, seed: int = 11) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"w:s1": 4e-3 * np.sin(np.arange(n) / 20.0),  # m, float32 in mm
            "w:s2": np.round(rng.uniform(-3e-2, 3e-2, n), 6),  # m, int16 counts of 1 µm
            "e:g1": np.round(rng.uniform(0, 500, n)) * 1e-6}  # strain, uint32 in µm/m


def _connected(spec, slave: SimulatedModbusSlave):
    if slave.transport == "tcp":
        return replace(spec, modbus=replace(spec.modbus, tcp_port=slave.tcp_port))
    return replace(spec, port=slave.port_path)


# ---- the codec -------------------------------------------------------------------------------

def test_register_layouts_of_a_known_value():
    one = 1.0  # float32 0x3F800000
    assert encode(one, Register(0, data_type="float32")) == [0x3F80, 0x0000]
    assert encode(one, Register(0, data_type="float32", word_order="little")) == [0, 0x3F80]
    assert encode(one, Register(0, data_type="float32", byte_order="little")) == [0x803F, 0]
    assert encode(-2, Register(0, data_type="int16")) == [0xFFFE]
    assert encode(0x01020304, Register(0, data_type="uint32", word_order="little")) == [
        0x0304, 0x0102]
    assert decode([0xF03F, 0x0000, 0x0000, 0x0000],
                  Register(0, data_type="float64", byte_order="little")) == 1.0


@pytest.mark.parametrize("data_type", list(DATA_TYPES))
@pytest.mark.parametrize("word_order", ["big", "little"])
@pytest.mark.parametrize("byte_order", ["big", "little"])
def test_codec_round_trips_every_type_and_order(data_type, word_order, byte_order):
    reg = Register(0, data_type=data_type, word_order=word_order, byte_order=byte_order)
    rng = np.random.default_rng(3)
    for _ in range(50):
        if data_type.startswith("float"):
            x = float(np.float32(rng.normal() * 1e3)) if data_type == "float32" else \
                rng.normal() * 1e6
        else:
            bits = 8 * 2 * reg.count
            lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if data_type[0] == "i" else \
                (0, (1 << bits) - 1)
            x = float(rng.integers(lo, hi, endpoint=True))
        words = encode(x, reg)
        assert len(words) == reg.count and all(0 <= w <= 0xFFFF for w in words)
        assert decode(words, reg) == x


def test_read_plan_asks_each_table_once_when_the_span_fits():
    regs = [Register(10, data_type="float32"), Register(0, "input", "int16"),
            Register(12, data_type="uint32"), Register(200, data_type="uint16")]
    assert read_plan(regs) == [("holding", 10, 4), ("holding", 200, 1), ("input", 0, 1)]


# ---- the site file ---------------------------------------------------------------------------

@pytest.mark.parametrize(("change", "message"), [
    ({"channels": [{"name": "w:s1", "address": 1, "data_type": "float16"}]},
     ("site.toml: devices[0].channels[0].data_type: unknown data_type 'float16'; did you mean "
     "'float64'? (expected one of 'int16', 'uint16'")),
    ({"channels": [{"name": "w:s1", "address": 1, "register": "coil"}]},
     ("devices[0].channels[0].register: unknown register 'coil' (expected one of 'holding', "
     "'input')")),
    ({"channels": [{"name": "w:s1", "data_type": "int16"}]},
     "devices[0].channels[0].address: missing required key"),
    ({"channels": [{"name": "w:s1", "address": 4, "data_type": "float32"},
                   {"name": "w:s2", "address": 5}]},
     "devices[0].channels[1].address: holding register 5 is also read by channels[0]"),
    ({"channels": [{"name": "w:s1", "address": 65535, "data_type": "int32"}]},
     "devices[0].channels[0].address: int32 at 65535 runs past register 65535"),
    ({"baudrate": 9600}, "devices[0].baudrate: only for Modbus RTU"),
    ({"unit": 300}, "devices[0].unit: slave id must be 0..247, got 300"),
    ({"rate_hz": 10.0}, "devices[0].rate_hz: unknown key"),
    ({"channels": [{"name": "w:s1", "address": 1, "head": 2}]},
     "devices[0].channels[0].head: unknown key"),
    ({"channels": [{"name": "axle:d1", "address": 1}]},
     "devices[0].channels[0].name: modbus devices feed sample channels only"),
])
def test_site_file_errors_name_the_file_and_key(change, message):
    with pytest.raises(ConfigError) as err:
        parse_devices([_device(**change)], "site.toml")
    assert message in str(err.value)


def test_rtu_without_a_port_and_tcp_port_out_of_range():
    dev = _device("rtu")
    del dev["port"]
    with pytest.raises(ConfigError, match=r"devices\[0\]\.port: missing required key"):
        parse_devices([dev], "site.toml")
    with pytest.raises(ConfigError, match=r"devices\[0\]\.port: TCP port must be 1\.\.65535"):
        parse_devices([_device(port=70000)], "site.toml")


def test_units_fold_into_scale_and_poll_hz_is_the_rate():
    spec = _spec()
    assert spec.rate_hz == 100.0 and spec.kind == "modbus"
    s1, s2, g1 = spec.channels
    assert (s1.scale, s1.units, s2.scale, g1.scale, g1.units) == (1e-3, "m", 1e-6, 1e-6, "1")
    assert spec.modbus.transport == "tcp" and spec.modbus.unit == 3
    assert [r.data_type for r in spec.modbus.registers] == ["float32", "int16", "uint32"]


# ---- through pymodbus's server ----------------------------------------------------------------

@pytest.mark.parametrize(("transport", "poll_hz"), [("tcp", 100.0), ("rtu", 40.0)])
def test_every_served_sample_is_read_exactly_on_the_poll_grid(transport, poll_hz):
    n = 120
    spec = _spec(transport, poll_hz=poll_hz)
    sig = _signals(n)
    sig["w:s1"][70] = 0.02  # outside the channel's range: saturated
    with SimulatedModbusSlave(spec, sig, faults={40: "exception"}) as slave:
        ad = make_adapter(_connected(spec, slave))
        assert isinstance(ad, ModbusAdapter)
        ad.open()
        got = collect(ad, 3 * n, timeout=30.0)  # until the slave has nothing more
        assert slave.done.is_set()
    rej = got.kind("rejected")
    busy = [e for e in rej if e.data["reason"] == "exception" and e.data["exception_code"] == 6]
    assert len(busy) == 1 and busy[0].raw == bytes([0x83, 6]) and busy[0].data["poll"] >= 40
    assert [e.channel for e in rej if e.data["reason"] == "saturated"] == ["w:s1"]
    # after the last sample the slave answers "device failure" (4): rejected, never a sample
    assert {e.data["exception_code"] for e in rej if e.data["reason"] == "exception"} <= {4, 6}
    for name, atol in (("w:s1", 1e-9), ("w:s2", 1e-15), ("e:g1", 1e-15)):  # counts × scale
        lost = [40, 70] if name == "w:s1" else [40]
        np.testing.assert_allclose(got.values(name), np.delete(sig[name], lost), rtol=0,
                                   atol=atol)
        blocks = got.channel(name)
        assert [b.seq for b in blocks] == list(range(len(blocks)))
    cmap = got.kind("clock_map")
    assert len(cmap) == 1 and cmap[0].data["anchor"]["reads"] >= 2
    T, period = cmap[0].data["host_ns"], 1e9 / poll_hz
    for b in got.channel("w:s2"):  # every block starts on a poll of the grid T + k / poll_hz
        k = (b.start_ns - T) / period
        assert abs(k - round(k)) * period <= 1
    assert ad.stats.samples_ok == 3 * (n - 1) - 1


def test_a_slave_that_never_answers_is_counted_as_timeouts():
    with socket.socket() as silent:  # accepts the connection (backlog), answers nothing
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        spec = _spec(poll_hz=50.0, timeout_s=0.05)
        spec = replace(spec, modbus=replace(spec.modbus, tcp_port=silent.getsockname()[1]))
        ad = ModbusAdapter(spec)
        ad.open()
        got = collect(ad, 4, timeout=10.0)
    rej = got.kind("rejected")
    assert ad.stats.samples_ok == 0 and len(rej) >= 4
    assert {e.data["reason"] for e in rej} == {"timeout"}
    assert rej[0].raw == bytes([0x03, 0, 10, 0, 4])  # the request: fc 3, address 10, 4 regs


def test_a_refused_connection_is_a_device_error_naming_host_and_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, not listening: connections are refused
        spec = _spec()
        ad = ModbusAdapter(replace(spec, modbus=replace(spec.modbus, tcp_port=port)))
        with pytest.raises(DeviceError, match=rf"device 'logger': cannot open: .*127\.0\.0\.1:"
                                              rf"{port}"):
            ad.open()
    assert ad.stats.faults == 1 and not ad.is_open
    ad.close()  # harmless


def test_register_words_of_the_simulated_slave_match_the_spec():
    spec = _spec()
    rows = register_words(spec, {"w:s1": np.array([1e-3]), "w:s2": np.array([-2e-6]),
                                 "e:g1": np.array([7e-6])})
    # w:s1 = 1 mm as float32, low word first; w:s2 = -2 µm in int16; e:g1 = 7 µm/m
    assert rows == [{("holding", 10): 0, ("holding", 11): 0x3F80, ("input", 0): 0xFFFE,
                     ("holding", 12): 0, ("holding", 13): 7}]


def test_a_slave_that_goes_away_is_a_fault_and_what_was_read_is_kept():
    n = 1000
    spec = _spec(poll_hz=100.0)
    sig = _signals(n)
    slave = SimulatedModbusSlave(spec, sig)
    ad = ModbusAdapter(_connected(spec, slave))
    ad.open()
    got = Collected()
    try:
        while ad.polls < 10:
            got.add(ad.poll(0.05))
    finally:
        slave.close()  # the server closes its connections
    with pytest.raises(DeviceError, match=r"device 'logger': ConnectionError: 127\.0\.0\.1:"):
        for _ in range(20):
            got.add(ad.poll(0.05))
    assert ad.stats.faults == 1
    ad.close()  # the acquisition loop closes a faulted device: the held polls come out
    got.add(ad.drain())
    np.testing.assert_allclose(got.values("w:s1"), sig["w:s1"][:ad.polls - 1], rtol=0,
                               atol=1e-9)
    with pytest.raises(DeviceError, match="cannot open: cannot connect to 127.0.0.1:"):
        ad.open()  # nobody listens any more: the loop retries later


def test_timeouts_reach_the_device_health_with_the_request_as_example():
    from acquire.device_status import DeviceHealth

    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        spec = _spec(poll_hz=50.0, timeout_s=0.05)
        ad = ModbusAdapter(replace(spec, modbus=replace(spec.modbus,
                                                        tcp_port=silent.getsockname()[1])))
        ad.open()
        got = collect(ad, 3, timeout=10.0)
    health = DeviceHealth(kind="modbus")
    for e in got.events:
        health.add(e, now=0.0)
    snap = health.snapshot(now=1.0)
    assert snap["state"] == "warn" and snap["samples"] == 0
    assert snap["rejected"]["timeout"]["example"] == "03 00 0a 00 04"
    assert health.snapshot(now=10.0)["state"] == "error"  # every poll rejected for > 5 s
