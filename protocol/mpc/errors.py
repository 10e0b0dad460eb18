"""Exceptions raised by the engine; none of them ever carries share values."""


class ProtocolError(RuntimeError):
    """A protocol step could not be carried out (mismatched inputs, bad state)."""


class ShareError(ProtocolError):
    """Shares were combined incorrectly (different parties, sessions, shapes or scales)."""


class FrameError(ProtocolError):
    """A received frame failed validation (header, session, sequence, shape, size)."""


class PeerTimeout(ProtocolError):
    """A peer did not deliver an expected message within the timeout."""

    def __init__(self, peer: int, label: str, timeout_s: float) -> None:
        super().__init__(f"timed out after {timeout_s:.1f} s waiting for party {peer} (op '{label}')")
        self.peer = peer
        self.label = label
        self.timeout_s = timeout_s


class PeerAborted(ProtocolError):
    """Another party of the session failed, so this one stops too.

    `cause`: why the session failed where it first failed, as that party's abort said ("at party 1: timed out
    after 10.0 s waiting for party 2 (op '...')"): an engine error's text, which names parties and ops and
    never a value, or only an error's type (protocol.net.zenoh_transport.abort_reason); None if it said nothing."""

    def __init__(self, message: str, cause: str | None = None) -> None:
        super().__init__(message if not cause else f"{message}: {cause}")
        self.cause = cause or None


class PeerLost(PeerTimeout):
    """A peer this party needs left the network (its liveliness token disappeared).

    A PeerTimeout (and so a ProtocolError) that is raised as soon as the loss
    is known, instead of after the full receive timeout.
    """

    def __init__(self, peer: int, label: str) -> None:
        ProtocolError.__init__(self, f"party {peer} left the network (liveliness lost) during op '{label}'")
        self.peer = peer
        self.label = label
        self.timeout_s = 0.0


class Stopped(ProtocolError):
    """This party was asked to stop (SIGTERM) during a session: it gives the session up and tells its peers."""
