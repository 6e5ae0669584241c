"""Zenoh transport for bridgeid: settings, safe session configuration, key names, publish, subscribe.

Key space (one site per deployment)::

    bridgeid/<site>/raw/<sensor>       SampleBlock, protobuf (wire.py)
    bridgeid/<site>/frame/<device>     FrameBlock: a device's channels of one time, protobuf
                                       (wire_frame.py)
    bridgeid/<site>/preview/<sensor>   decimated preview, JSON
    bridgeid/<site>/event              Event, JSON
    bridgeid/<site>/result             identification result, JSON
    bridgeid/<site>/status             status, JSON

``<site>`` and ``<sensor>`` are single key chunks. A channel name such as ``"w:s4"`` is mapped to a
chunk by percent-encoding every byte outside ``[A-Za-z0-9_.-]`` as ``%XX`` (upper-case hex of its
UTF-8 bytes): ``"w:s4"`` -> ``"w%3As4"``. The mapping is reversible (:func:`chunk_to_name`), keeps
``/``, ``*``, ``$``, ``?``, ``#`` (which Zenoh reserves) and ``:`` out of keys, and leaves plain
names unchanged. Zenoh itself accepts ``:``, but keys also become file and storage names in
Zenoh storages, where ``:`` is not portable.

Sessions are never opened with Zenoh's default configuration (which listens on every interface and
multicasts): :func:`make_config` always disables multicast scouting and sets the listen and
connect endpoints explicitly, from validated :class:`ZenohSettings`.

Field network (TLS and user/password authentication). On a network others can reach, the
acquisition nodes and the pipeline talk TLS only, each side proves it holds a certificate signed
by the site's CA, and every session is authenticated by user and password::

    [zenoh]
    mode = "peer"
    listen = ["tls/10.0.0.2:7447"]          # the pipeline laptop's address on the field LAN
    [zenoh.tls]
    root_ca = "pki/site-ca.pem"             # relative paths: from the site file's folder
    certificate = "pki/pipeline.pem"        # this node's certificate (SAN = its address)
    private_key = "pki/pipeline.key"        # keep it 0600
    mutual = true                           # connecting peers must present a CA-signed cert
    [zenoh.auth]
    user = "pipeline"
    password_file = "pki/pipeline.password" # first line = the password (never in the site file)
    dictionary_file = "pki/users.txt"       # "user:password" lines accepted from peers

An acquisition node connects with ``connect = ["tls/10.0.0.2:7447"]``, its own certificate, and
its user/password listed in the pipeline's dictionary. A peer with a certificate the CA did not
sign, or a wrong password, is refused (``tests/test_security_tls.py``).

History for a late or restarted subscriber (``[zenoh] history_s``, default 60 s). Zenoh keeps
nothing for a subscriber that was not there. Every message but previews is numbered per key
(stream id and sequence number in its attachment), each publisher keeps its last ``history_s``
seconds per key and answers history queries, and a subscriber created with ``history=True`` (the
pipeline's) asks for them, stitches them to the live stream in order, once each, and says when
its catch-up is complete; gaps the numbers reveal are counted. The protocol, and why it replaced
``zenoh.ext``'s advanced publisher/subscriber, are in :mod:`pipeline.core.history`. The cache costs
about ``history_s`` × the raw data rate (≈ 8.5 bytes per sample: 16 channels at 1 kHz for 60 s
≈ 8 MB). Declare the subscriber once its session is connected (:func:`wait_connected`): the first
query then reaches the caches at once instead of after ``history_wait_s``.
"""

from __future__ import annotations

from pipeline.core.site.transport import (
    DEFAULT_HISTORY_S,
    AuthSettings,
    TlsSettings,
    ZenohSettings,
    free_port,
    loopback_settings,
    parse_history,
    parse_zenoh,
)
from pipeline.core.transport.keys import (
    KEY_ROOT,
    chunk_to_name,
    key_for,
    name_to_chunk,
    parse_key,
    site_prefix,
)
from pipeline.core.transport.publisher import Publisher, cache_depth
from pipeline.core.transport.session import connected, make_config, open_session, wait_connected
from pipeline.core.transport.subscriber import Received, Subscriber, SubscriberStats

__all__ = [
    "DEFAULT_HISTORY_S",
    "KEY_ROOT",
    "AuthSettings",
    "Publisher",
    "Received",
    "Subscriber",
    "SubscriberStats",
    "TlsSettings",
    "ZenohSettings",
    "cache_depth",
    "chunk_to_name",
    "connected",
    "free_port",
    "key_for",
    "loopback_settings",
    "make_config",
    "name_to_chunk",
    "open_session",
    "parse_history",
    "parse_key",
    "parse_zenoh",
    "site_prefix",
    "wait_connected",
]
