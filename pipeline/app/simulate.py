"""``bridgeid simulate --config SITE.toml``: simulated devices standing in for a site's real ones.

For every serial device a simulated sensor speaks the device's protocol on a new pty; for every
CAN device a simulated node presents itself as an slcan adapter on a pty (a CANopen node sends
its TPDOs, encoded from its EDS by the canopen package); for every Modbus device pymodbus's own
server is the slave, RTU on a pty or TCP on 127.0.0.1. The paths (ports) are printed so the
site file can point ``port`` (serial, Modbus RTU), ``host``/``port`` (Modbus TCP) or
``interface = "slcan"``, ``channel`` (CAN) at them and ``bridgeid live`` can be rehearsed
without hardware. The signals are the site's simulated
passages (:func:`~pipeline.sim.streams.passage_series`).
"""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np

from acquire.can.simulated import SlcanPtyNode, encode_frames
from acquire.serial.simulated import SimulatedSerialSensor
from pipeline.app.status_lines import print_site_notes
from pipeline.core.errors import ConfigError
from pipeline.core.site.config import SiteConfig
from pipeline.sim.scenario import SimulationOptions
from pipeline.sim.streams import hit_columns, passage_series


def rehearse(site: SiteConfig, opts: SimulationOptions, *, pace: float = 1.0,
             stop: threading.Event | None = None) -> int:
    """Start the devices, print where they are, run until every sample is sent, ``stop`` is
    set (0) or SIGTERM/SIGINT comes (one line, 128 + the signal's number)."""
    from pipeline.app.supervise import StopSignals

    with StopSignals() as signals:
        rc = _run_devices(site, opts, pace, stop or signals.event)
    return signals.exit_status("simulate", None) or rc


def _run_devices(site: SiteConfig, opts: SimulationOptions, pace: float,
                 stop: threading.Event) -> int:
    specs = list(site.devices)
    if not specs:
        raise ConfigError(f"{site.path}: devices: nothing to simulate (no [[devices]])")
    rates = {s.rate_hz for s in specs}
    series = passage_series(site, replace(opts, rate_hz=max(rates)))
    running = []
    try:
        for spec in specs:
            missing = [ch.name for ch in spec.channels if ch.name not in series.signals]
            if missing:
                raise ConfigError(f"{site.path}: device {spec.id!r}: the simulation has no "
                                  f"channel {missing[0]!r}")
            if spec.kind in ("serial", "sim_serial"):
                values = np.stack([series.signals[ch.name] for ch in spec.channels], axis=1)
                dev = SimulatedSerialSensor(
                    values, spec.rate_hz, spec.protocol, pace,
                    heads=[ch.head for ch in spec.channels],
                    scale=[ch.scale for ch in spec.channels],
                    offset=[ch.offset for ch in spec.channels], decimals=9,
                    fmt=spec.serial_format).start()
                print(f"{spec.id}: serial {spec.protocol} at {spec.rate_hz:g} Hz on "
                      f"{dev.port_path}  (set port = \"{dev.port_path}\")", flush=True)
            elif spec.kind == "modbus":
                dev = _modbus_slave(spec, series.signals, pace)
            elif spec.kind == "canopen":
                from acquire.canopen.simulated import tpdo_frames

                frames = tpdo_frames(spec, series.signals)
                per_sample = max(1, len({ch.message for ch in spec.channels}))
                dev = SlcanPtyNode(frames, spec.rate_hz, pace, per_sample=per_sample)
                print(f"{spec.id}: CANopen node {spec.canopen.node_id} (slcan) at "
                      f"{spec.rate_hz:g} Hz on {dev.port_path}  (set interface = \"slcan\", "
                      f"channel = \"{dev.port_path}\")", flush=True)
            else:
                frames = encode_frames(series.signals, spec.channels, spec.dbc)
                per_sample = max(1, len({ch.message for ch in spec.channels if not ch.is_event}))
                dev = SlcanPtyNode(frames, spec.rate_hz, pace, per_sample=per_sample)
                print(f"{spec.id}: CAN (slcan) at {spec.rate_hz:g} Hz on {dev.port_path}  (set "
                      f"interface = \"slcan\", channel = \"{dev.port_path}\")", flush=True)
            running.append(dev)
        print(f"{len(series.vehicles)} passage(s) over {series.recording.t[-1]:.0f} s of "
              f"simulated time at {pace:g}× real time; Ctrl-C stops.", flush=True)
        while not stop.is_set():
            if all(getattr(d, "done", None) is not None and d.done.is_set() for d in running
                   if hasattr(d, "done")) and all(
                    d.wait_done(0.0) for d in running if isinstance(d, SimulatedSerialSensor)):
                break
            stop.wait(0.5)
    finally:
        for d in running:
            d.close()
    return 0


def _modbus_slave(spec, signals, pace: float):  # type: ignore[no-untyped-def]
    """pymodbus's server as the slave of a modbus device, sampling the passage on its clock."""
    from acquire.modbus.simulated import SimulatedModbusSlave

    slave = SimulatedModbusSlave(spec, {ch.name: signals[ch.name] for ch in spec.channels},
                                 advance="time", pace=pace)
    unit = spec.modbus.unit
    if slave.transport == "tcp":
        print(f"{spec.id}: Modbus TCP slave {unit} at {spec.rate_hz:g} Hz on 127.0.0.1:"
              f"{slave.tcp_port}  (set host = \"127.0.0.1\", port = {slave.tcp_port})",
              flush=True)
    else:
        print(f"{spec.id}: Modbus RTU slave {unit} at {spec.rate_hz:g} Hz on {slave.port_path}  "
              f"(set port = \"{slave.port_path}\")", flush=True)
    return slave


def run(args) -> int:
    from dataclasses import replace

    from pipeline.core.csvdata import write_csv
    from pipeline.core.site.config import load_site
    from pipeline.sim.scenario import simulate_site

    site = load_site(args.config)
    print_site_notes(site)
    opts = site.simulation
    if args.seed is not None:
        opts = replace(opts, seed=args.seed)
    if args.csv is None:
        return rehearse(site, opts, pace=args.pace)
    rec = simulate_site(site, opts)
    # The site's axle detectors write their hits as h: columns, as a DAQ exports them.
    hits, notes = hit_columns(site, rec)
    for note in notes:
        print(f"note: {note}")
    columns = {**rec.channels, **hits}
    write_csv(args.csv, rec.t, columns)
    print(f"wrote {len(rec.t)} samples × {len(columns)} channels to {args.csv} "
          f"(true EI = {rec.EI:.6e} N m²)")
    return 0
