"""The CAN adapter of the vehicle path (python-can + cantools, no JAX): a DBC and a TOML mapping.

``load_mapping(path or "wbjax" / "dbw_example")`` reads and checks a mapping; ``CanAdapter``
encodes commands and decodes reports; ``send_frames`` sends and reports failures.
"""

from wbjax.rt.can.adapter import CanAdapter, SendFailed, bus_is_off, send_frames
from wbjax.rt.can.mapping import BUILTIN_MAPPINGS, Mapping, MappingError, load_mapping

__all__ = [
    "BUILTIN_MAPPINGS",
    "CanAdapter",
    "Mapping",
    "MappingError",
    "SendFailed",
    "bus_is_off",
    "load_mapping",
    "send_frames",
]
