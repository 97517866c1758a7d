"""The checksum of the Tesla Model 3 party-bus messages, registered as ``"tesla"`` (a mapping
plugin: ``plugins = ["tesla_checksum"]``): the sum of the frame's bytes other than the checksum
byte plus the low and high byte of the arbitration ID, mod 256. Written for wbjax's tests."""

from wbjax.rt.can.integrity import register_checksum


def tesla(data: bytes, frame_id: int) -> int:
    return (sum(data) + (frame_id & 0xFF) + ((frame_id >> 8) & 0xFF)) & 0xFF


register_checksum("tesla", tesla, replace=True)
