"""The host side of the controller protocol (protocol/PROTOCOL.md): codec, message table, serial link."""

from .codec import Frame, FrameError, StreamDecoder, decode_one, encode
from .link import ControllerError, Link, LinkError, LinkTimeout, PortLost
from .messages import RangeError

__all__ = ["ControllerError", "Frame", "FrameError", "Link", "LinkError", "LinkTimeout", "PortLost", "RangeError",
           "StreamDecoder", "decode_one", "encode"]
