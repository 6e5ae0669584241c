"""bridgeid: a bridge's flexural stiffness EI from ordinary truck passages.

The face for Python users (a notebook, a script)::

    from pipeline import load_site, read_record, identify, diagnose
    site = load_site("site.toml")
    record = read_record("passage.csv", site)
    ident = identify(site, record)          # ident.EI, ident.EI_std in N·m²
    diag = diagnose(site, record, ident)    # diag.EI_after; print(diag.summary())

Names are imported when first used, so ``import pipeline`` is cheap and a part of the house
(``pipeline.core``, ``pipeline.stream``, ...) does not load the rest.
"""

from __future__ import annotations

import importlib

from pipeline.core.version import __version__

#: public name -> the module that defines it
_FACE = {
    "load_site": "pipeline.core.site.config",
    "parse_site": "pipeline.core.site.config",
    "SiteConfig": "pipeline.core.site.config",
    "read_record": "pipeline.app.library",
    "identify": "pipeline.app.library",
    "diagnose": "pipeline.app.library",
    "simulate_passage": "pipeline.app.library",
    "PassageAnalysis": "pipeline.app.passage",
    "Diagnosis": "pipeline.loop.diagnose",
    "PassagePipeline": "pipeline.stream.identifier",
    "BridgeidError": "pipeline.core.errors",
    "ConfigError": "pipeline.core.errors",
    "DataError": "pipeline.core.errors",
    "IdentifiabilityError": "pipeline.core.errors",
    "DeviceError": "pipeline.core.errors",
    "LogError": "pipeline.core.errors",
}

__all__ = [
    "BridgeidError",
    "ConfigError",
    "DataError",
    "DeviceError",
    "Diagnosis",
    "IdentifiabilityError",
    "LogError",
    "PassageAnalysis",
    "PassagePipeline",
    "SiteConfig",
    "__version__",
    "diagnose",
    "identify",
    "load_site",
    "parse_site",
    "read_record",
    "simulate_passage",
]


def __getattr__(name: str):
    try:
        module = _FACE[name]
    except KeyError:
        raise AttributeError(f"module 'pipeline' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
