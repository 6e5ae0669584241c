"""Registry: device kind -> adapter class, imported lazily by dotted path (python-can style).

Importing an adapter pulls in its optional dependency (pyserial, python-can, cantools) only when a
device of that kind is configured; a missing dependency becomes a DeviceError naming the module.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import TYPE_CHECKING

from acquire.adapter import Adapter
from pipeline.core.errors import ConfigError, DeviceError
from pipeline.core.site.devices import DeviceSpec

if TYPE_CHECKING:
    import numpy as np

_REGISTRY: dict[str, str] = {
    "serial": "acquire.serial.adapter:SerialAdapter",
    "can": "acquire.can.adapter:CanAdapter",
    "sim_serial": "acquire.serial.simulated:SimSerialAdapter",
    "sim_can": "acquire.can.simulated:SimCanAdapter",
    "modbus": "acquire.modbus.adapter:ModbusAdapter",
    "canopen": "acquire.canopen.adapter:CanopenAdapter",
}


def kinds() -> tuple[str, ...]:
    """The registered device kinds, e.g. ``("serial", "can", ...)``."""
    return tuple(_REGISTRY)


def register(kind: str, target: str) -> None:
    """Register (or replace) the adapter class of a device kind; it is imported on first use.

    Parameters
    ----------
    kind : str
        The device kind, as ``[[devices]] kind`` names it.
    target : str
        ``"package.module:ClassName"``.

    Raises
    ------
    ValueError
        ``target`` has no ``:``.
    """
    if ":" not in target:
        raise ValueError(f"target must be 'module:Class', got {target!r}")
    _REGISTRY[kind] = target


def adapter_class(kind: str) -> type[Adapter]:
    """Import and return the adapter class of a device kind.

    Parameters
    ----------
    kind : str

    Returns
    -------
    type of Adapter

    Raises
    ------
    DeviceError
        An unknown kind, a module (or its optional dependency) that cannot be imported (named
        in the message), or a target that is not an Adapter subclass.
    """
    try:
        target = _REGISTRY[kind]
    except KeyError:
        raise DeviceError(f"unknown device kind {kind!r} (known: {', '.join(_REGISTRY)})") from None
    module_name, _, cls_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        missing = exc.name or module_name
        raise DeviceError(f"device kind {kind!r} needs module {missing!r}, which cannot be "
                          f"imported: {exc}") from exc
    try:
        cls = getattr(module, cls_name)
    except AttributeError:
        raise DeviceError(f"device kind {kind!r}: {module_name} has no {cls_name}") from None
    if not (isinstance(cls, type) and issubclass(cls, Adapter)):
        raise DeviceError(f"device kind {kind!r}: {target} is not an Adapter")
    return cls


def make_adapter(spec: DeviceSpec,
                 signals: Mapping[str, np.ndarray] | None = None) -> Adapter:
    """Build the adapter for a device through the registry.

    Parameters
    ----------
    spec : DeviceSpec
        The device's ``[[devices]]`` entry.
    signals : mapping of str to numpy.ndarray, optional
        Channel → values in SI units, fed by the simulated kinds (``sim_*``); must be None
        for real ones.

    Returns
    -------
    Adapter
        Not yet opened.

    Raises
    ------
    DeviceError
        As :func:`adapter_class`.
    ConfigError
        A simulated kind without ``signals``, or a real kind with them.
    """
    cls = adapter_class(spec.kind)
    if spec.kind.startswith("sim_"):
        if signals is None:
            raise ConfigError(f"device {spec.id!r}: kind {spec.kind!r} needs signals to simulate")
        return cls(spec, signals)  # type: ignore[call-arg]
    if signals is not None:
        raise ConfigError(f"device {spec.id!r}: kind {spec.kind!r} is a real device; "
                          "signals are only for sim_* kinds")
    return cls(spec)
