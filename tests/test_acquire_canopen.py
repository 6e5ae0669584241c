"""CANopen nodes (TPDO mapping from the EDS, encoded by the canopen package, decoded by the CAN
adapter) and J1939 PGNs from any source address, on python-can's virtual bus."""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path

import numpy as np
import pytest

from acquire.can.adapter import CanAdapter, j1939_pgn
from acquire.can.simulated import SimulatedCanNode, encode_frames, readdressed
from acquire.canopen.adapter import CanopenAdapter
from acquire.canopen.simulated import NODE_EDS, SimulatedCanopenNode, tpdo_frames
from acquire.registry import make_adapter
from pipeline.core.eds import tpdo_database
from pipeline.core.errors import ConfigError
from pipeline.core.site.devices import parse_devices
from tests.support.adapters import collect, no_leaks


@pytest.fixture(autouse=True)
def _leak_check():
    with no_leaks():
        yield


def _device(bus: str, **extra) -> dict:
    dev = {"id": "node5", "kind": "canopen", "interface": "virtual", "channel": bus,
           "eds": NODE_EDS, "node_id": 5, "rate_hz": 100.0, "block_size": 20,
           "channels": [
               {"name": "w:s1", "object": "Displacement 1", "unit": "mm"},
               {"name": "w:s2", "object": "0x2001", "unit": "µm", "range": [-0.005, 0.005]},
               {"name": "e:g1", "object": "Strain 1", "unit": "µm/m",
                "counter": "Sample counter"}]}
    dev.update(extra)
    return dev


def _signals(n: int) -> dict[str, np.ndarray]:
    i = np.arange(n)
    return {"w:s1": 1e-3 * np.sin(i / 10.0),  # m; REAL32 in mm
            "w:s2": np.round(2e-3 * np.cos(i / 7.0), 6),  # m; INTEGER32 in µm
            "e:g1": np.round(np.linspace(-3e-4, 3e-4, n), 6)}  # strain; INTEGER16 in µm/m


def test_tpdo_mapping_is_read_from_the_eds():
    db = tpdo_database(NODE_EDS, 5)
    by_name = {m.name: m for m in db.messages}
    assert set(by_name) == {"TxPDO1_node5", "TxPDO2_node5"}
    t1, t2 = by_name["TxPDO1_node5"], by_name["TxPDO2_node5"]
    assert (t1.frame_id, t1.length, t1.cycle_time) == (0x185, 8, 10)  # $NODEID+0x180, 10 ms
    assert (t2.frame_id, t2.length) == (0x285, 4)
    d1, d2 = t1.signals
    assert (d1.name, d1.start, d1.length, d1.is_float) == ("Displacement 1", 0, 32, True)
    assert (d2.name, d2.start, d2.length, d2.is_signed) == ("Displacement 2", 32, 32, True)
    assert tpdo_database(NODE_EDS, 9).messages[0].frame_id == 0x189


def test_objects_resolve_by_name_or_index_and_the_rate_must_match_the_event_timer():
    spec = parse_devices([_device("x")], "site.toml")[0]
    assert [(c.message, c.signal, c.counter) for c in spec.channels] == [
        ("TxPDO1_node5", "Displacement 1", ""), ("TxPDO1_node5", "Displacement 2", ""),
        ("TxPDO2_node5", "Strain 1", "Sample counter")]
    assert [c.scale for c in spec.channels] == [1e-3, 1e-6, 1e-6]
    with pytest.raises(ConfigError, match=r"devices\[0\]\.channels\[0\]\.object: message "
                       r"'TxPDO1_node5': period 10 ms \(event timer in the EDS\) contradicts "
                       r"rate_hz = 200"):
        parse_devices([_device("x", rate_hz=200.0)], "site.toml")  # TPDO1 comes every 10 ms


@pytest.mark.parametrize(("change", "message"), [
    ({"node_id": 0}, "site.toml: devices[0].node_id: CANopen node ids are 1..127, got 0"),
    ({"eds": "missing.eds"}, "devices[0].eds: EDS/DCF file "),
    ({"dbc": "x.dbc"}, "devices[0].dbc: unknown key"),
    ({"channels": [{"name": "w:s1", "object": "Displacement 9"}]},
     "devices[0].channels[0].object: object 'Displacement 9' is not mapped to a TPDO of node 5"),
    ({"channels": [{"name": "w:s1", "object": "0x2000", "counter": "Sample counter"}]},
     "devices[0].channels[0].counter: 'Sample counter' is sent in TxPDO2_node5"),
    ({"channels": [{"name": "w:s1", "message": "DISP_A", "signal": "Disp1"}]},
     "devices[0].channels[0].message: unknown key"),
])
def test_site_file_errors_name_the_file_and_key(change, message):
    with pytest.raises(ConfigError) as err:
        parse_devices([_device("x", **change)], "site.toml")
    assert message in str(err.value)


def test_a_relative_eds_resolves_against_the_site_file(tmp_path: Path):
    (tmp_path / "eds").mkdir()
    shutil.copy(NODE_EDS, tmp_path / "eds" / "node.eds")
    spec = parse_devices([_device("x", eds="eds/node.eds")], str(tmp_path / "site.toml"))[0]
    assert spec.canopen.eds == str(tmp_path / "eds" / "node.eds")


def test_every_tpdo_sample_is_decoded_and_lost_frames_are_gaps():
    n = 400
    bus = f"co-{uuid.uuid4().hex}"
    spec = parse_devices([_device(bus)], "site.toml")[0]
    sig = _signals(n)
    sig["w:s2"][50] = 0.0071  # outside the channel's range: saturated
    ad = make_adapter(spec)
    assert isinstance(ad, CanopenAdapter)
    ad.open()  # the receiver first: a virtual bus keeps no history
    node = SimulatedCanopenNode(spec, sig, faults={200: "drop"}, start_counter=65500).start()
    try:
        got = collect(ad, 3 * (n - 1), timeout=20.0)
    finally:
        node.close()
    assert ad.stats.lines_or_frames_rejected == {"saturated": 1}
    for name, atol in (("w:s1", 1e-10), ("w:s2", 1e-15), ("e:g1", 1e-15)):
        lost = [50, 200] if name == "w:s2" else [200]
        np.testing.assert_allclose(got.values(name), np.delete(sig[name], lost), rtol=0,
                                   atol=atol)
        assert {b.units for b in got.channel(name)} == {"1" if name == "e:g1" else "m"}
    # TPDO1 by its event timer, TPDO2 by its counter (wrapping at 65536): one frame lost each
    gaps = {(g.channel, g.data["missing"]) for g in got.kind("gap")}
    assert gaps == {("w:s1", 1), ("w:s2", 1), ("e:g1", 1)}
    assert {e.data["message"] for e in got.kind("clock_map")} == {"TxPDO1_node5",
                                                                  "TxPDO2_node5"}


def test_canopen_encoding_matches_cantools_decoding_bit_for_bit():
    spec = parse_devices([_device("x")], "site.toml")[0]
    sig = _signals(50)
    db = tpdo_database(NODE_EDS, 5)
    frames = tpdo_frames(spec, sig)
    assert [f.arbitration_id for f in frames[:2]] == [0x185, 0x285]
    for i in range(50):
        d1 = db.decode_message(0x185, frames[2 * i].data)
        d2 = db.decode_message(0x285, frames[2 * i + 1].data)
        assert d1["Displacement 1"] == np.float32(sig["w:s1"][i] * 1e3)
        assert d1["Displacement 2"] == round(sig["w:s2"][i] * 1e6)
        assert (d2["Strain 1"], d2["Sample counter"]) == (round(sig["e:g1"][i] * 1e6), i)


# ---- J1939 ------------------------------------------------------------------------------------

J1939_DBC = """VERSION ""
NS_ :
BS_:
BU_: SENSOR
BO_ 2566852640 DISP_J: 8 SENSOR
 SG_ Disp1 : 0|16@1- (0.01,0) [-300|300] "mm" Vector__XXX
 SG_ Counter : 16|8@1+ (1,0) [0|255] "" Vector__XXX
BO_ 2364481054 PDU1_J: 8 SENSOR
 SG_ Load : 0|16@1+ (0.1,0) [0|6000] "kN" Vector__XXX
 SG_ Counter : 16|8@1+ (1,0) [0|255] "" Vector__XXX
BA_DEF_ "ProtocolType" STRING ;
BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG";
BA_DEF_DEF_ "ProtocolType" "";
BA_DEF_DEF_ "VFrameFormat" "ExtendedCAN";
BA_ "ProtocolType" "J1939";
BA_ "VFrameFormat" BO_ 2566852640 3;
"""  # DISP_J: 0x18FF1020, a J1939 PG (PGN 0xFF10 from 0x20); PDU1_J: 0x0CEF1E1E, plain
#    extended CAN in the DBC (PGN 0xEF00, PDU1: to 0x1E from 0x1E)


def test_j1939_pgn_ignores_priority_source_and_pdu1_destination():
    assert j1939_pgn(0x18FF1020) == j1939_pgn(0x0CFF10A7) == 0xFF10  # PDU2: PS is in the PGN
    assert j1939_pgn(0x18EA2031) == j1939_pgn(0x18EAFF00) == 0xEA00  # PDU1: PS = destination
    assert j1939_pgn(0x19FF1020) == 0x1FF10  # the data page bit belongs to the PGN


@pytest.mark.parametrize("flag", [False, True])
def test_a_pgn_from_another_source_address_decodes_as_the_dbc_message(tmp_path, flag):
    dbc = tmp_path / "j1939.dbc"
    dbc.write_text(J1939_DBC)
    bus = f"j-{uuid.uuid4().hex}"
    dev = {"id": "truck", "kind": "can", "interface": "virtual", "channel": bus,
           "dbc": "j1939.dbc", "rate_hz": 100.0, "block_size": 25,
           "channels": [{"name": "w:s1", "message": "DISP_J", "signal": "Disp1"},
                        {"name": "F:T1a1", "message": "PDU1_J", "signal": "Load"}]}
    if flag:
        dev["j1939"] = True
    spec = parse_devices([dev], str(tmp_path / "site.toml"))[0]
    n = 150
    sig = {"w:s1": np.round(np.sin(np.arange(n) / 9.0) * 0.1, 5),
           "F:T1a1": np.round(np.linspace(1e4, 2e5, n), -2)}
    ad = CanAdapter(spec)
    ad.open()
    node = SimulatedCanNode(sig, spec.rate_hz, spec.channels, spec.dbc,
                            {"interface": "virtual", "channel": bus})
    assert {hex(f.arbitration_id) for f in node.frames} == {"0x18ff1020", "0xcef1e1e"}
    node.frames = readdressed(node.frames, source_address=0x42, priority=3)
    node.start()
    try:
        got = collect(ad, 2 * n, timeout=20.0)
    finally:
        node.close()
    # DISP_J is a J1939 PG in the DBC: matched on its PGN whichever the flag
    np.testing.assert_allclose(got.values("w:s1"), sig["w:s1"], rtol=0, atol=0.5e-5)
    if flag:  # j1939 = true: every extended message of the device by its PGN
        np.testing.assert_allclose(got.values("F:T1a1"), sig["F:T1a1"], rtol=0, atol=50.0)
        assert ad.stats.rejected_total == 0
    else:  # PDU1_J is plain extended CAN in the DBC: another source is another id
        assert got.values("F:T1a1").size == 0
        assert ad.stats.lines_or_frames_rejected == {"unknown_id": n}
        assert {e.data["can_id"] for e in got.kind("rejected")} == {0x0CEF1E42}


def test_frames_readdressed_keep_data_and_time():
    frames = encode_frames({"w:s1": np.zeros(3)}, parse_devices(
        [{"id": "c", "kind": "can", "interface": "virtual", "channel": "x", "rate_hz": 1000.0,
          "channels": [{"name": "w:s1", "message": "DISP_A", "signal": "Disp1"}]}],
        "<t>")[0].channels, rate_hz=1000.0)
    again = readdressed(frames, 7)
    assert [(a.data, a.timestamp, a.arbitration_id) for a in again] == [
        (f.data, f.timestamp, f.arbitration_id) for f in frames]  # standard ids: untouched
    with pytest.raises(ValueError, match="0..253"):
        readdressed(frames, 254)


def test_a_site_read_without_its_files_is_resolved_by_the_adapter():
    """A site stored in a log is read back with check_files off: the objects stay as written
    until the adapter reads the EDS; a rate the TPDO contradicts is then named with the EDS."""
    spec = parse_devices([_device("x")], "log.mcap (stored)", check_files=False)[0]
    assert [c.signal for c in spec.channels] == ["Displacement 1", "0x2001", "Strain 1"]
    ad = CanopenAdapter(spec)
    assert [c.signal for c in ad.spec.channels] == ["Displacement 1", "Displacement 2",
                                                     "Strain 1"]
    bad = parse_devices([_device("x", rate_hz=200.0)], "log.mcap (stored)",
                        check_files=False)[0]
    with pytest.raises(ConfigError, match=r"device 'node5': .*bridgeid_node\.eds: .*period 10 "
                                          r"ms"):
        CanopenAdapter(bad)
