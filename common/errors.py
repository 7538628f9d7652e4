"""The error every decoder of received bytes raises: messages (`common.protocol`) and frames (`common.images`)."""


class DecodeError(ValueError):
    """A received payload is not a valid message; the message says why."""
