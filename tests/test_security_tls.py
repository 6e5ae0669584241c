"""Security: a locked-down field network and logs that are only data.

* ``[zenoh.tls]`` / ``[zenoh.auth]`` are validated (file, key and reason in every error);
* on loopback, with certificates generated here by the ``openssl`` CLI: an authenticated TLS peer
  exchanges bridgeid messages; a wrong password, or a certificate the site CA did not sign, is
  refused (nothing arrives, no session);
* replay and identification never execute anything from a log: pickle payloads in an
  attachment, in metadata and in messages are read as bytes, and nothing they encode runs.
"""

from __future__ import annotations

import pickle
import queue
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from pipeline.core.block import SampleBlock
from pipeline.core.errors import ConfigError, DataError
from pipeline.core.transport import (
    Publisher,
    Subscriber,
    ZenohSettings,
    free_port,
    make_config,
    parse_zenoh,
)

WHERE = "sites/field.toml"


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """A site CA, a certificate for 127.0.0.1 signed by it, a client certificate, and a
    self-signed certificate of nobody; passwords and the users file."""
    assert shutil.which("openssl"), "the openssl CLI is needed to make test certificates"
    d = tmp_path_factory.mktemp("pki")
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
             "ca.pem", "-days", "2", "-subj", "/CN=bridgeid test site CA", cwd=d)
    (d / "san.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for name in ("pipeline", "daq"):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
                 f"{name}.csr", "-subj", "/CN=127.0.0.1", cwd=d)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                 "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "san.cnf",
                 cwd=d)
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "rogue.key", "-out",
             "rogue.pem", "-days", "2", "-subj", "/CN=127.0.0.1", "-addext",
             "subjectAltName=IP:127.0.0.1", cwd=d)
    (d / "pipeline.password").write_text("pipe-secret\n")
    (d / "daq.password").write_text("daq-secret\n")
    (d / "wrong.password").write_text("guess\n")
    (d / "users.txt").write_text("daq:daq-secret\n")
    return d


def _listener(pki: Path, port: int) -> ZenohSettings:
    return parse_zenoh({
        "mode": "peer", "listen": [f"tls/127.0.0.1:{port}"],
        "tls": {"root_ca": str(pki / "ca.pem"), "certificate": str(pki / "pipeline.pem"),
                "private_key": str(pki / "pipeline.key"), "mutual": True},
        "auth": {"user": "pipeline", "password_file": str(pki / "pipeline.password"),
                 "dictionary_file": str(pki / "users.txt")}}, WHERE)


def _connector(pki: Path, port: int, *, cert: str = "daq", password: str = "daq",
               root_ca: str = "ca") -> ZenohSettings:
    return parse_zenoh({
        "mode": "peer", "connect": [f"tls/127.0.0.1:{port}"],
        "tls": {"root_ca": str(pki / f"{root_ca}.pem"), "certificate": str(pki / f"{cert}.pem"),
                "private_key": str(pki / f"{cert}.key"), "mutual": True},
        "auth": {"user": "daq", "password_file": str(pki / f"{password}.password")}}, WHERE)


def test_tls_and_auth_settings_validated(pki: Path) -> None:
    s = _listener(pki, 7447)
    assert s.tls is not None and s.tls.mutual and s.auth is not None and s.auth.user == "pipeline"
    conf = make_config(s)
    assert str(pki / "pipeline.pem") in conf.get_json("transport/link/tls/listen_certificate")
    assert "pipe-secret" in conf.get_json("transport/auth/usrpwd/password")
    bad = [
        ({"mode": "peer", "listen": ["tls/127.0.0.1:1"]}, "zenoh.tls: endpoint"),
        ({"mode": "peer", "connect": ["tcp/127.0.0.1:1"], "tls": {"root_ca": "nope.pem"}},
         "zenoh.tls.root_ca: no such file"),
        ({"mode": "peer", "connect": ["tcp/127.0.0.1:1"], "tls": {"root_ca": str(pki / "ca.pem"),
                                                               "ca": 1}}, "zenoh.tls.ca: unknown key"),
        ({"mode": "peer", "listen": ["tls/127.0.0.1:1"], "tls": {"root_ca": str(pki / "ca.pem")}},
         "certificate, private_key"),
        ({"mode": "peer", "connect": ["tcp/127.0.0.1:1"],
          "tls": {"root_ca": str(pki / "ca.pem"), "mutual": True}}, "certificate: required"),
        ({"mode": "peer", "connect": ["tcp/127.0.0.1:1"], "auth": {"user": "daq"}},
         "password_file: required"),
        ({"mode": "peer", "connect": ["tcp/127.0.0.1:1"],
          "auth": {"user": "a:b", "password_file": str(pki / "daq.password")}}, "user"),
        ({"mode": "peer", "listen": ["tcp/127.0.0.1:1"],
          "auth": {"user": "a", "password_file": str(pki / "daq.password")}}, "dictionary_file"),
    ]
    for table, needle in bad:
        with pytest.raises(ConfigError) as info:
            parse_zenoh(table, WHERE)
        assert WHERE in str(info.value) and needle in str(info.value), (table, info.value)


def _exchange(listen: ZenohSettings, connect: ZenohSettings, timeout: float) -> bool:
    """True when a block published by the connecting peer reaches the listener's subscriber."""
    with Subscriber(listen, "field", kinds={"raw"}) as sub:
        try:
            pub = Publisher(connect, "field")
        except Exception:  # noqa: BLE001 - a refused session may fail to open at all
            return False
        with pub:
            block = SampleBlock("w:s1", 1, 100.0, np.arange(5.0), 0)
            for _ in range(int(timeout / 0.1)):
                pub.publish_block(block)
                try:
                    msg = sub.get(timeout=0.1)
                except queue.Empty:
                    continue
                assert msg.decoded.channel == "w:s1"
                np.testing.assert_array_equal(msg.decoded.values, block.values)
                return True
    return False


def test_authenticated_tls_peer_exchanges_data(pki: Path) -> None:
    port = free_port()
    assert _exchange(_listener(pki, port), _connector(pki, port), timeout=10.0)


@pytest.mark.parametrize("who", ["wrong_password", "untrusted_cert", "untrusted_server"])
def test_wrong_password_or_untrusted_certificate_refused(pki: Path, who: str) -> None:
    port = free_port()
    connect = {"wrong_password": _connector(pki, port, password="wrong"),
               "untrusted_cert": _connector(pki, port, cert="rogue"),
               # the client trusts only the rogue CA: the real server is not trusted
               "untrusted_server": _connector(pki, port, root_ca="rogue")}[who]
    assert not _exchange(_listener(pki, port), connect, timeout=2.0)


# ---- logs are data ----------------------------------------------------------------------

class _Boom:
    """Unpickling this would create ``marker`` (it never may)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_replay_and_identify_never_unpickle_a_log(tmp_path: Path) -> None:
    from importlib import resources

    from pipeline.app.cli import main
    from pipeline.core import topics, wire
    from pipeline.service.recorder import CONFIG_ATTACHMENT, METADATA_NAME
    from replay.reader import open_log
    from replay.reidentify import reidentify

    marker = tmp_path / "EXECUTED"
    payload = pickle.dumps(_Boom(marker))
    site_text = resources.files("pipeline.sites").joinpath("demo.toml").read_text("utf-8")
    path = tmp_path / "evil.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="bridgeid", library="evil")
        w.add_metadata(METADATA_NAME, {"site": "a2-demo", "software_version": "x",
                                       "pickle": payload.hex()})
        w.add_attachment(0, 0, CONFIG_ATTACHMENT, "application/toml", site_text.encode())
        w.add_attachment(0, 0, "state.pkl", "application/python-pickle", payload)
        spec = topics.TOPICS["raw"]
        sid = w.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
        cid = w.register_channel("/raw/w:s4", spec.message_encoding, sid)
        pk = w.register_schema("python.pickle", "pickle", b"")
        pcid = w.register_channel("/state", "pickle", pk)
        ev = topics.TOPICS["event"]
        esid = w.register_schema(ev.schema_name, ev.schema_encoding, ev.schema_data)
        ecid = w.register_channel("/event", ev.message_encoding, esid)
        for i in range(5):
            b = SampleBlock("w:s4", 10**18 + i * 10**9, 200.0, np.zeros(200), i)
            w.add_message(cid, 10**18 + i, wire.encode_block(b), 10**18 + i)
            w.add_message(pcid, 10**18 + i, payload, 10**18 + i)
            w.add_message(cid, 10**18 + i, payload, 10**18 + i)  # pickle where a block belongs
            w.add_message(ecid, 10**18 + i, payload, 10**18 + i)
        w.finish()
    with open_log(path) as log:
        assert log.metadata.extra[METADATA_NAME]["pickle"] == payload.hex()
        seen = list(log.messages(decode=False))
        # decoding meets the pickle where a block belongs: a DataError naming the topic
        with pytest.raises(DataError, match="/raw/w:s4"):
            list(log.messages())
    assert any(m.topic == "/state" and m.data == payload and m.decoded is None for m in seen)
    assert sum(m.data == payload for m in seen) == 15  # every copy read back as bytes
    with pytest.raises(DataError):
        reidentify(str(path))
    main(["identify", str(path)])  # an error report, not an execution
    assert not marker.exists()
