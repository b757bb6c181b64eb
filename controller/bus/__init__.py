"""The servo bus: the transport seam (``transport``) and the half-duplex line (``bus``)."""
