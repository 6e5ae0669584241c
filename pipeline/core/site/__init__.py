"""The site file: one TOML file describing a bridge, its sensors, vehicles, devices and runs,
validated into typed settings before anything starts.

:func:`load_site` and :func:`parse_site` (:mod:`.config`) give a :class:`SiteConfig`; each
table has its own module: ``[[devices]]`` (:mod:`.devices`, with :mod:`.serial_formats`,
:mod:`.can_timing`, :mod:`.channel_units`), ``[zenoh]`` (:mod:`.transport`), ``[import]``
(:mod:`.imports`), ``[identify]`` (:mod:`.identify`), ``[live_view]`` (:mod:`.live_view`),
``[logging]`` (:mod:`.logs`), ``[simulation]`` (:mod:`.simulation`); every table is checked
key by key by :class:`~.table.Table`.
"""

from pipeline.core.site.config import (
    Axle,
    AxleDetector,
    SensorSpec,
    SiteConfig,
    Structure,
    Support,
    Vehicle,
    load_site,
    parse_site,
)

__all__ = ["Axle", "AxleDetector", "SensorSpec", "SiteConfig", "Structure", "Support",
           "Vehicle", "load_site", "parse_site"]
