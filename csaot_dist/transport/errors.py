"""The transport's errors: what the bus cannot do (``TransportError``); the codec's own is ``CodecError``."""


class TransportError(RuntimeError):
    """The bus cannot do what was asked: endpoint in use, hub unreachable, closed bus, bad zenoh config."""
